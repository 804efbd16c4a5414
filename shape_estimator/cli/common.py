"""What every command-line tool shares: one-line errors with exit status 2, JSON I/O, and
stopping a child process."""
from __future__ import annotations

import json
import signal
import subprocess
import sys
from pathlib import Path


def stop_process(process: subprocess.Popen | None, first_signal=signal.SIGINT, timeout_s: float = 15.0):
    """Send ``first_signal`` (a ROS node shuts down cleanly on SIGINT) and wait; escalate to
    SIGTERM, then SIGKILL. Returns the exit code (None: never started)."""
    if process is None:
        return None
    for sig in (first_signal, signal.SIGTERM, signal.SIGKILL):
        if process.poll() is not None:
            break
        try:
            process.send_signal(sig)
        except ProcessLookupError:
            break
        try:
            process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            continue
    return process.returncode


class InputError(ValueError):
    """A bad command-line input; the message names the field or file."""


def read_json(path: str, what: str = 'input') -> dict:
    try:
        text = sys.stdin.read() if path == '-' else Path(path).read_text()
    except OSError as error:
        raise InputError(f'{what}: cannot read {path} ({error.strerror})') from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as error:
        raise InputError(f'{what}: {path} is not valid JSON ({error.msg} at line {error.lineno})') from None
    if not isinstance(data, dict):
        raise InputError(f'{what}: {path} must hold a JSON object')
    return data


def write_json(data, path: str | None) -> None:
    text = json.dumps(data, indent=2) + '\n'
    if path in (None, '-'):
        sys.stdout.write(text)
    else:
        Path(path).write_text(text)


def run(main_function, argv=None) -> int:
    """Run a tool's main; bad input (any ValueError, which the library's errors are) is one
    line on stderr and exit status 2."""
    try:
        return int(main_function(argv) or 0)
    except ValueError as error:
        print(f'error: {error}', file=sys.stderr)
        return 2
