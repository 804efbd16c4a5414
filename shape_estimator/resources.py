"""Finding files installed with the package (parameters, models) without ROS being required."""
from __future__ import annotations

import os
import sys
from pathlib import Path

PACKAGE_NAME = 'shape_estimator'


class ResourceError(FileNotFoundError):
    """A package file was not found; the message lists every place that was searched."""


def share_directories() -> list[Path]:
    """Candidate share directories, most specific first: the ament index (when AMENT_PREFIX_PATH
    finds the package: colcon installs and venvs with AMENT_PREFIX_PATH set), then
    <sys.prefix>/share/shape_estimator (pip install into a venv), then the source tree."""
    candidates = []
    if os.environ.get('AMENT_PREFIX_PATH'):
        try:
            from ament_index_python.packages import PackageNotFoundError, get_package_share_directory
            try:
                candidates.append(Path(get_package_share_directory(PACKAGE_NAME)))
            except PackageNotFoundError:
                pass
        except ImportError:
            pass
    candidates.append(Path(sys.prefix) / 'share' / PACKAGE_NAME)
    candidates.append(Path(__file__).resolve().parent.parent)   # the repository (source checkout)
    unique = []
    for candidate in candidates:
        if candidate not in unique:
            unique.append(candidate)
    return unique


def resolve_share_path(path: str) -> Path:
    """An absolute path unchanged (it must exist); a relative one (e.g. 'config/models/car.yaml')
    against the first share directory that has it. Raises ResourceError naming what was tried."""
    if not str(path).strip():
        raise ResourceError('empty path: expected a file name such as config/models/car.yaml')
    given = Path(os.path.expanduser(str(path)))
    if given.is_absolute():
        if not given.exists():
            raise ResourceError(f'{given}: no such file')
        return given
    tried = []
    for directory in share_directories():
        candidate = directory / given
        if candidate.exists():
            return candidate
        tried.append(str(candidate))
    raise ResourceError(f'{path}: not found in the package share directories; tried {", ".join(tried)}')
