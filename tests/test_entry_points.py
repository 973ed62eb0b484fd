"""A third-party controller installed through the ``flightsvc.controllers`` entry point, made the way a
newcomer would: the controller template copied into a package of its own (a temporary directory with the
module and a ``*.dist-info/entry_points.txt``, on PYTHONPATH).  The contract test flies it, ``fly --help``
lists it, a spec string builds it; a plug-in that fails to load is a one-line error."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from flightsvc.control import CONTROLLER_REGISTRY, make_controller
from flightsvc.control.model import PAPER_VEHICLE

REPO = Path(__file__).resolve().parents[1]
TEMPLATE = REPO / "flightsvc" / "control" / "controller_template.py"


def _install(site: Path, entry_points: str) -> None:
    src = TEMPLATE.read_text().replace('"controller_template"', '"throwaway"').replace("hidden=True", "hidden=False")
    (site / "throwaway_ctrl.py").write_text(src)
    dist = site / "throwaway_ctrl-0.1.dist-info"
    dist.mkdir()
    (dist / "METADATA").write_text("Metadata-Version: 2.1\nName: throwaway-ctrl\nVersion: 0.1\n")
    (dist / "entry_points.txt").write_text(entry_points)


@pytest.fixture()
def site(tmp_path: Path) -> Path:
    d = tmp_path / "site"
    d.mkdir()
    _install(d, "[flightsvc.controllers]\nthrowaway = throwaway_ctrl:TemplateController\n"
                "broken = no_such_module_for_tests:Controller\n")
    return d


def _env(site: Path) -> dict[str, str]:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(site), str(REPO), env.get("PYTHONPATH", "")])
    return env


def test_installed_controller_is_built_from_a_spec(site: Path) -> None:
    sys.path.insert(0, str(site))
    CONTROLLER_REGISTRY.refresh()
    try:
        assert {"throwaway", "broken"} <= set(CONTROLLER_REGISTRY.names())
        c = make_controller("throwaway:kp_s2=5", PAPER_VEHICLE)
        assert c.name == "throwaway" and c.kp_s2 == 5.0
        assert CONTROLLER_REGISTRY.get("throwaway").source.startswith("entry point flightsvc.controllers:throwaway")
        with pytest.raises(ValueError, match=r"controller 'throwaway': unknown key 'kp'.*kp_s2"):
            make_controller("throwaway:kp=5", PAPER_VEHICLE)
        with pytest.raises(ValueError, match=r"controller plug-in 'broken' failed to load .*no_such_module_for_tests"):
            make_controller("broken", PAPER_VEHICLE)
    finally:
        sys.path.remove(str(site))
        CONTROLLER_REGISTRY.refresh()
    assert "throwaway" not in CONTROLLER_REGISTRY.names()


def test_installed_controller_is_listed_by_fly_help(site: Path) -> None:
    p = subprocess.run([sys.executable, "-m", "flightsvc", "fly", "--help"], capture_output=True, text=True,
                       env=_env(site), cwd=site, timeout=120)
    assert p.returncode == 0, p.stderr
    lines = [ln.strip() for ln in p.stdout.splitlines()]
    assert any(ln.startswith("throwaway ") and "near-hover pd" in ln.lower() and "kp_s2" in ln for ln in lines), p.stdout
    assert any(ln.startswith("broken ") and "failed to load" in ln for ln in lines), p.stdout
    # and choosing the broken one is a one-line error before any process starts
    p = subprocess.run([sys.executable, "-m", "flightsvc", "fly", "--controller", "broken"], capture_output=True,
                       text=True, env=_env(site), cwd=site, timeout=120)
    assert p.returncode == 2 and p.stderr.count("\n") == 1 and "failed to load" in p.stderr, p.stderr


def test_installed_controller_is_flown_by_the_contract_test(site: Path) -> None:
    p = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rA", "-p", "no:cacheprovider", "-k", "throwaway",
                        str(REPO / "tests" / "test_controller_contract.py")],
                       capture_output=True, text=True, env=_env(site), cwd=REPO, timeout=600)
    assert p.returncode == 0, p.stdout[-3000:]
    passed = [ln for ln in p.stdout.splitlines() if ln.startswith("PASSED") and "[throwaway" in ln]
    assert any("test_hover_command_is_finite_and_of_declared_kind[throwaway-" in ln for ln in passed), p.stdout
    assert any("test_nan_input_gives_non_finite_command_not_exception[throwaway-" in ln for ln in passed)
    assert len(passed) >= 10
