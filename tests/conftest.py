import pytest

from whydrive.world.town import Town


@pytest.fixture(scope="session")
def town01() -> Town:
    return Town.named("town01")


@pytest.fixture(scope="session")
def town02() -> Town:
    return Town.named("town02")
