"""The optional parts: without its extra, each says which one to install, in one line."""

from __future__ import annotations

import sys
import tomllib
from pathlib import Path

import numpy as np
import pytest

from swarmshare.protocol.errors import LocalError
from swarmshare.services import cli
from swarmshare.services.config import load_config
from swarmshare.services.extras import EXTRAS, MissingExtra, needed
from swarmshare.services.vehicles import make_vehicle

REPO = Path(__file__).resolve().parents[2]
PAPER = REPO / "scenarios" / "paper.toml"
#: The modules that import an extra's libraries at their top.
USERS = ("analysis.figures", "vehicles.px4", "vehicles.emulator")


def hide(monkeypatch: pytest.MonkeyPatch, *libraries: str) -> None:
    """Make ``libraries`` (and what imports them) unimportable for this test, as if not
    installed."""
    users = tuple(f"swarmshare.services.{m}" for m in USERS)
    for name in list(sys.modules):
        if name.partition(".")[0] in libraries or name.startswith(users):
            monkeypatch.delitem(sys.modules, name)
    for user in users:  # `from package import module` finds a loaded one on its package
        parent, _, module = user.rpartition(".")
        monkeypatch.delattr(sys.modules[parent], module, raising=False)
    for library in libraries:
        monkeypatch.setitem(sys.modules, library, None)


def test_a_missing_library_of_an_extra_names_the_extra_and_anything_else_is_a_broken_install(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    hide(monkeypatch, "matplotlib")
    with (
        pytest.raises(MissingExtra, match=r"needs the 'plots' extra .*swarmshare\[plots\]"),
        needed("plots", "the plot"),
    ):
        import matplotlib  # noqa: F401
    with pytest.raises(ModuleNotFoundError), needed("plots", "the plot"):
        import no_such_library  # type: ignore[import-not-found]  # noqa: F401
    assert issubclass(MissingExtra, LocalError)  # the CLI's exit code 2, one line
    extras = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]
    extras = extras["optional-dependencies"]
    assert set(EXTRAS) < set(extras) and extras["all"] == [f"swarmshare[{','.join(EXTRAS)}]"]


def test_the_report_without_matplotlib_is_one_line_naming_the_plots_extra(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tests.services.test_report import make_run_folder

    folder = make_run_folder(tmp_path).out
    hide(monkeypatch, "matplotlib")
    assert cli.main(["report", str(folder)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [
        "swarmshare report: the report's figures needs the 'plots' extra (matplotlib is not "
        "installed): pip install 'swarmshare[plots]'"
    ]


def test_a_mavsdk_vehicle_or_the_emulator_without_mavsdk_name_the_px4_extra(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    hide(monkeypatch, "mavsdk", "pymavlink")
    cfg = load_config(PAPER, {"vehicle.kind": "mavsdk", "timing.speed": 1.0})
    with pytest.raises(MissingExtra, match=r"vehicle.kind = \"mavsdk\" needs the 'px4' extra"):
        make_vehicle(cfg, 0, np.zeros(4))
    assert cli.main(["vehicle-sim", "--instance", "0"]) == 2
    assert "needs the 'px4' extra (pymavlink is not installed)" in capsys.readouterr().err
