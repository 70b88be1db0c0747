"""The frozen program (``make package`` first; run with ``make package-test``, i.e. ``pytest -m package``).

Runs dist/lumistage/lumistage as a lab PC would: every subcommand is found, the studio's
self-test passes under Xvfb, ``lumistage demo`` passes, the resources and pyserial's URL
handlers are inside, and what a CPU build must not carry (CUDA, WebEngine, tests) is not.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tarfile
from pathlib import Path

import pytest

pytestmark = pytest.mark.package

ROOT = Path(__file__).resolve().parent.parent
APP = ROOT / "dist" / "lumistage"
EXE = APP / ("lumistage.exe" if sys.platform == "win32" else "lumistage")
SIZE_LIMIT = 1536 * 2**20  # a CPU build: torch's CPU library dominates (docs/install.md)


@pytest.fixture(scope="module")
def exe() -> Path:
    if not EXE.exists():
        pytest.fail(f"{EXE} not found: run `make package` first")
    return EXE


def frozen(exe: Path, *args: str, timeout: float = 120, cwd: Path | None = None,
           env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    full_env = {**os.environ, "LUMISTAGE_DEBUG": "1", **(env or {})}
    full_env.pop("PYTHONPATH", None)  # the frozen program must need nothing from the checkout
    return subprocess.run([str(exe), *args], capture_output=True, text=True, timeout=timeout,
                          cwd=cwd, env=full_env)


def test_every_subcommand_is_found_frozen(exe: Path, tmp_path: Path) -> None:
    res = frozen(exe, "--help", cwd=tmp_path)
    assert res.returncode == 0, res.stderr
    commands = sorted(p.stem[4:].replace("_", "-") for p in (ROOT / "app" / "cli").glob("cmd_*.py"))
    missing = [c for c in commands if c not in res.stdout]
    assert not missing, f"subcommands missing from the frozen build: {missing}\n{res.stdout}"


def test_resources_are_bundled(exe: Path) -> None:
    inner = APP / "_internal" / "resources"
    for rel in ("rigs/mini.json", "rigs/kang2018.json", "rigs/kang2018-gt.json"):
        assert (inner / rel).is_file(), rel
    for src in (ROOT / "resources").rglob("*"):
        if src.is_file():
            assert (inner / src.relative_to(ROOT / "resources")).is_file(), src


def test_rig_and_export_run_frozen(exe: Path, tmp_path: Path) -> None:
    res = frozen(exe, "rig", "info", "kang2018", cwd=tmp_path)
    assert res.returncode == 0 and "10240 LEDs" in res.stdout, res.stdout + res.stderr
    res = frozen(exe, "export", "glossy-checker", "--resolution", "32", "--format", "gltf",
                 "--out", str(tmp_path / "s.glb"), cwd=tmp_path)
    assert res.returncode == 0, res.stdout + res.stderr
    assert (tmp_path / "s.glb").read_bytes()[:4] == b"glTF"


def test_serial_url_handlers_are_bundled(exe: Path) -> None:
    """pyserial finds socket://, loop:// ... by importing serial.urlhandler.protocol_<scheme>."""
    suffix = ".exe" if sys.platform == "win32" else ""
    viewer = Path(sys.executable).with_name(f"pyi-archive_viewer{suffix}")
    res = subprocess.run([str(viewer), "-r", "-b", str(exe)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    for module in ("serial.urlhandler.protocol_socket", "serial.urlhandler.protocol_loop",
                   "serial.urlhandler.protocol_rfc2217", "app.cli.cmd_studio", "app.cli.cmd_export"):
        assert module in res.stdout, module


def test_frozen_capture_talks_to_the_frozen_virtual_rig_over_socket(exe: Path, tmp_path: Path) -> None:
    """The LED protocol over socket://127.0.0.1:PORT, as with a rig behind a serial-to-TCP bridge."""
    proc = subprocess.Popen([str(exe), "virtual-rig", "serve", "--port", "0"], stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, cwd=tmp_path)
    try:
        line = proc.stdout.readline() if proc.stdout else ""
        assert "socket://127.0.0.1:" in line, line
        url = line[line.index("socket://"):].split()[0]
        res = frozen(exe, "capture", "--model", "mini-16", "--device", url, "--binning", "4",
                     "--out", str(tmp_path / "session"), timeout=300, cwd=tmp_path)
        assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
        assert (tmp_path / "session" / "manifest.json").is_file()
    finally:
        proc.terminate()
        proc.wait(timeout=30)


def test_studio_self_test_frozen(exe: Path, tmp_path: Path) -> None:
    """Under X (Xvfb, pytest-xvfb) on the xcb platform; without a display server the frozen
    studio's own headless path (Qt's offscreen platform, GL by EGL)."""
    on_x = bool(os.environ.get("DISPLAY"))
    out = tmp_path / "self-test"
    res = frozen(exe, "studio", "--self-test", str(out), timeout=600, cwd=tmp_path,
                 env={"QT_QPA_PLATFORM": "xcb"} if sys.platform.startswith("linux") and on_x else None)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert res.stdout.strip().splitlines()[-1] == "READY", res.stdout[-2000:]
    assert list(out.glob("*.png")), "no screenshots"


def test_demo(exe: Path, tmp_path: Path) -> None:
    """The whole chain frozen (capture, reconstruct, OLAT ground truth, renders, scores), small."""
    out = tmp_path / "demo"
    res = frozen(exe, "demo", "--out", str(out), "--sample", "glossy-checker", "--resolution", "8",
                 "--binning", "8", timeout=600, cwd=tmp_path)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert (out / "report.json").is_file() and (out / "comparison.png").is_file()


def test_reconstruct_on_a_local_dask_cluster_frozen(exe: Path, tmp_path: Path) -> None:
    """Dask inside the build: its configuration files, comm backends and worker processes
    (multiprocessing spawn of the frozen program) reconstruct a small session."""
    session = tmp_path / "session"
    res = frozen(exe, "capture", "--model", "mini-16", "--binning", "8", "--out", str(session), timeout=300,
                 cwd=tmp_path)
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    res = frozen(exe, "reconstruct", str(session), "--out", str(tmp_path / "maps"), "--workers", "2",
                 "--chunk", "64", timeout=600, cwd=tmp_path)
    assert res.returncode == 0, res.stdout[-3000:] + res.stderr[-3000:]
    assert "local Dask cluster, 2 worker processes on 127.0.0.1" in res.stdout
    assert (tmp_path / "maps" / "maps.json").is_file()


def test_cpu_build_leaves_out_what_it_does_not_use(exe: Path) -> None:
    names = [p.name for p in APP.rglob("*") if p.is_file()]
    rel = [str(p.relative_to(APP)).replace("\\", "/") for p in APP.rglob("*") if p.is_file()]
    banned = ("libcudart", "libcublas", "libcudnn", "libnccl", "libnvrtc", "libtorch_cuda",
              "QtWebEngine", "libQt6WebEngine", "libQt6Quick", "libQt6Qml")
    assert not [n for n in names if n.startswith(banned)]
    assert not [r for r in rel if "/torch/include/" in r or "/torch/test/" in r]
    assert not [r for r in rel if r.startswith("_internal/tests/")]
    torch_bin = {p.name for p in (APP / "_internal" / "torch" / "bin").glob("*")}
    assert torch_bin <= {"torch_shm_manager", "torch_shm_manager.exe"}, torch_bin  # the rest are tests
    assert not [r for r in rel if "pytest" in r.split("/")[1:2]]
    size = sum(p.stat().st_size for p in APP.rglob("*") if p.is_file())
    assert size < SIZE_LIMIT, f"build is {size / 2**20:.0f} MiB"


def test_archive_and_desktop_entry(exe: Path) -> None:
    dist = ROOT / "dist"
    archives = sorted(dist.glob("lumistage-*.tar.gz")) + sorted(dist.glob("lumistage-*.zip"))
    assert archives, "no archive in dist/"
    if archives[0].suffix == ".gz":
        with tarfile.open(archives[0]) as tf:
            names = set(tf.getnames())
        assert "lumistage/lumistage" in names and "lumistage/_internal/resources/rigs/mini.json" in names
    if sys.platform.startswith("linux"):
        entry = (APP / "lumistage.desktop").read_text()
        keys = dict(line.split("=", 1) for line in entry.splitlines() if "=" in line)
        assert keys["Type"] == "Application" and keys["Icon"] == "lumistage"
        assert keys["Exec"].startswith("lumistage studio") and keys["Terminal"] == "false"
        assert (APP / "lumistage.svg").read_text().lstrip().startswith("<?xml")
        assert os.access(APP / "install-desktop-entry.sh", os.X_OK)
        if shutil.which("desktop-file-validate"):
            res = subprocess.run(["desktop-file-validate", str(APP / "lumistage.desktop")],
                                 capture_output=True, text=True)
            assert res.returncode == 0 and not res.stdout.strip(), res.stdout + res.stderr


def test_install_desktop_entry_script(exe: Path, tmp_path: Path) -> None:
    if not sys.platform.startswith("linux"):
        pytest.skip("the desktop entry is for Linux desktops")
    env = {**os.environ, "HOME": str(tmp_path), "XDG_DATA_HOME": str(tmp_path / "share")}
    res = subprocess.run([str(APP / "install-desktop-entry.sh")], capture_output=True, text=True, env=env)
    assert res.returncode == 0, res.stderr
    entry = (tmp_path / "share" / "applications" / "lumistage.desktop").read_text()
    assert f'Exec="{EXE}" studio' in entry and f"TryExec={EXE}" in entry
    assert (tmp_path / "share" / "icons" / "hicolor" / "scalable" / "apps" / "lumistage.svg").is_file()
    assert (tmp_path / ".local" / "bin" / "lumistage").resolve() == EXE.resolve()
