"""Fixtures shared by the node tests (the modules that define their own keep theirs)."""
import pytest


@pytest.fixture(scope='module')
def toy_file(tmp_path_factory):
    """ros_testing.toy_model(0), the node tests' small model, as a model file."""
    from ros_testing import toy_model
    from shape_estimator.models import save_model
    path = tmp_path_factory.mktemp('models') / 'toy.yaml'
    save_model(toy_model(0), path)
    return str(path)


@pytest.fixture(scope='module')
def peer(request):
    """A DDS participant of the test process (its own domain, loopback only), one per module."""
    from ros_testing import TestPeer
    participant = TestPeer(f'{request.module.__name__}_peer')
    yield participant
    participant.close()
