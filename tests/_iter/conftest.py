import pytest
from pathlib import Path

@pytest.fixture(scope="session")
def tiny_policy_run():
    return Path("/tmp/fh/run"), None
