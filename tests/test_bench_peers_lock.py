"""requirements/peers-lock.txt: Flower's virtualenv for `cvfl bench peers`, pinned, and why it is not cvfl's."""

import re
from pathlib import Path

from packaging.specifiers import SpecifierSet

ROOT = Path(__file__).resolve().parents[1]


def _pins(name: str) -> dict[str, str]:
    pins = {}
    for line in (ROOT / "requirements" / name).read_text().splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            match = re.fullmatch(r"([A-Za-z0-9_.\-\[\]]+)==([^ ;]+)( ;.*)?", line.strip())
            assert match, f"requirements/{name}: {line!r} is no exact pin"
            pins.setdefault(match[1].lower(), match[2])
    return pins


def test_the_lock_pins_flower_and_the_reference_machines_torch():
    pins = _pins("peers-lock.txt")
    assert pins["flwr"] == "1.42.0"
    assert pins["torch"] == "2.13.0"
    assert pins["ray"]  # the simulation engine's backend (flwr[simulation])
    assert (ROOT / "requirements" / "peers.in").read_text().split() == ["flwr[simulation]==1.42.0", "torch==2.13.0"]


def test_flower_cannot_share_cvfls_environment():
    # the decision behind a virtualenv of its own: flwr 1.42.0 declares protobuf>=5.28.0,<7.0.0 (its metadata),
    # cvfl's generated code needs what pyproject.toml asks; no protobuf is in both
    cvfl = re.findall(r"\"protobuf([^\"]+)\"", (ROOT / "pyproject.toml").read_text())[0]
    flower = SpecifierSet(">=5.28.0,<7.0.0")
    assert cvfl == ">=7.35"
    assert not [v for v in ("5.28.0", "6.33.6", "7.0.0", "7.35.0", "7.37.1") if v in flower and v in SpecifierSet(cvfl)]
    assert _pins("peers-lock.txt")["protobuf"] in flower and _pins("lock.txt")["protobuf"] in SpecifierSet(cvfl)
