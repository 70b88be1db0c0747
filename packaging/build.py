"""Build the one-folder Lumistage program and its archive (``make package``).

    python packaging/build.py [--no-archive] [--no-clean]

Runs PyInstaller on packaging/lumistage.spec (work files in build/pyinstaller, result in
dist/lumistage/), adds the Linux desktop entry, icon and installer script, writes
dist/lumistage/BUILD-INFO.json, prints the build's size and its largest parts, and packs
dist/lumistage-<version>-<platform>-<machine>.tar.gz (.zip on Windows). Needs the
``package`` extra (PyInstaller), which it installs with pip when it is missing.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import tarfile
import time
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
SPEC = ROOT / "packaging" / "lumistage.spec"
DIST = ROOT / "dist"
WORK = ROOT / "build" / "pyinstaller"
APP = DIST / "lumistage"
LINUX_FILES = ["lumistage.desktop", "lumistage.svg", "install-desktop-entry.sh"]


def version() -> str:
    import tomllib

    return tomllib.loads((ROOT / "pyproject.toml").read_text(encoding="utf-8"))["project"]["version"]


def folder_size(folder: Path) -> tuple[int, int]:
    files = [p for p in folder.rglob("*") if p.is_file() and not p.is_symlink()]
    return sum(p.stat().st_size for p in files), len(files)


def largest_parts(folder: Path, count: int = 12) -> list[tuple[str, int]]:
    """Sizes of the top-level entries of the bundle's library folder (_internal)."""
    inner = folder / "_internal" if (folder / "_internal").is_dir() else folder
    sizes = []
    for entry in inner.iterdir():
        size = folder_size(entry)[0] if entry.is_dir() else entry.stat().st_size
        sizes.append((entry.name, size))
    return sorted(sizes, key=lambda kv: -kv[1])[:count]


def mib(n: int) -> str:
    return f"{n / 2**20:,.1f} MiB"


def ensure_pyinstaller() -> None:
    """`make package` sets up the dev environment only: install the `package` extra if needed."""
    try:
        import PyInstaller  # noqa: F401
    except ImportError:
        print('PyInstaller is missing: pip install -e ".[package]"', flush=True)
        res = subprocess.run([sys.executable, "-m", "pip", "install", "-q", "-e", f"{ROOT}[package]"])
        if res.returncode != 0:
            sys.exit('packaging/build.py: could not install the package extra (pip install -e ".[package]")')


def run_pyinstaller(clean: bool) -> None:
    ensure_pyinstaller()
    cmd = [sys.executable, "-m", "PyInstaller", "--noconfirm", "--distpath", str(DIST),
           "--workpath", str(WORK), str(SPEC)]
    if clean:
        cmd.insert(3, "--clean")
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, cwd=ROOT, check=True)


def add_platform_files() -> None:
    if sys.platform.startswith("linux"):
        for name in LINUX_FILES:
            shutil.copy2(ROOT / "packaging" / "linux" / name, APP / name)
        os.chmod(APP / "install-desktop-entry.sh", 0o755)


def write_build_info(size: int, files: int) -> dict:
    import numpy
    import torch

    info = {"format": "lumistage-build-info", "version": 1, "lumistage": version(),
            "built": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
            "platform": sys.platform, "machine": platform.machine(),
            "python": platform.python_version(), "torch": torch.__version__,
            "torch_cuda": torch.version.cuda, "numpy": numpy.__version__,
            "size_bytes": size, "files": files}
    tmp = APP / ".BUILD-INFO.json.tmp"
    tmp.write_text(json.dumps(info, indent=2) + "\n", encoding="utf-8")
    tmp.replace(APP / "BUILD-INFO.json")
    return info


def make_archive() -> Path:
    stem = f"lumistage-{version()}-{sys.platform}-{platform.machine().lower()}"
    if sys.platform == "win32":
        out = DIST / f"{stem}.zip"
        tmp = out.with_suffix(".zip.tmp")
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as zf:
            for p in sorted(APP.rglob("*")):
                zf.write(p, Path("lumistage") / p.relative_to(APP))
    else:
        out = DIST / f"{stem}.tar.gz"
        tmp = out.with_name(out.name + ".tmp")
        with tarfile.open(tmp, "w:gz", compresslevel=6) as tf:
            tf.add(APP, arcname="lumistage")
    tmp.replace(out)
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--no-archive", action="store_true", help="skip the .tar.gz / .zip")
    parser.add_argument("--no-clean", action="store_true", help="reuse PyInstaller's cache")
    args = parser.parse_args()
    start = time.time()
    run_pyinstaller(clean=not args.no_clean)
    add_platform_files()
    size, files = folder_size(APP)
    write_build_info(size, files)
    print(f"\nbuild: {APP} — {mib(size)} in {files:,} files ({time.time() - start:.0f} s)")
    for name, part in largest_parts(APP):
        print(f"  {mib(part):>12}  {name}")
    if not args.no_archive:
        archive = make_archive()
        print(f"archive: {archive} — {mib(archive.stat().st_size)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
