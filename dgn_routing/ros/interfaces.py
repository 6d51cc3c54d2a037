"""Build ``msg_schemas/`` into the ROS interface package ``dgn_routing_msgs``.

``rosidl_generate_interfaces`` runs with CMake and the machine's C compiler against the
ROS wheels in this Python environment (the recipe in ``ros2-wheels.md``), and installs
into the environment's prefix, where ``from dgn_routing_msgs.msg import ...`` finds it
with no further set-up. ``dgn-routing build-interfaces`` runs it; the README's install
commands call it. A rebuild is skipped when the installed package was built from the same
schema files (their hash is stored next to it).
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import sysconfig
import tempfile
from pathlib import Path

__all__ = ["build_interfaces", "schema_dir", "SCHEMA_PACKAGE"]

SCHEMA_PACKAGE = "dgn_routing_msgs"


def schema_dir() -> Path:
    """``msg_schemas/`` of a source checkout, else the copy installed under share/."""
    here = Path(__file__).resolve().parents[2] / "msg_schemas"
    if (here / "CMakeLists.txt").is_file():
        return here
    installed = Path(sys.prefix) / "share" / "dgn_routing" / "msg_schemas"
    if (installed / "CMakeLists.txt").is_file():
        return installed
    raise FileNotFoundError("msg_schemas/ not found (neither in the source tree nor under share/dgn_routing)")


def _schema_hash(src: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(src.rglob("*")):
        if p.is_file() and p.suffix in (".msg", ".srv", ".txt", ".xml"):
            h.update(p.relative_to(src).as_posix().encode())
            h.update(p.read_bytes())
    return h.hexdigest()


def build_interfaces(prefix: str | None = None, force: bool = False, quiet: bool = True) -> Path:
    """Generate and install the interface package; returns the stamp file path."""
    prefix = Path(prefix or sys.prefix)
    src = schema_dir()
    digest = _schema_hash(src)
    stamp = prefix / "share" / SCHEMA_PACKAGE / "schema.sha256"
    if not force and stamp.is_file() and stamp.read_text().strip() == digest:
        return stamp
    for tool in ("cmake", "make"):
        if shutil.which(tool) is None:
            raise RuntimeError(f"building the ROS interfaces needs {tool!r} on PATH")
    out = subprocess.DEVNULL if quiet else None
    with tempfile.TemporaryDirectory(prefix="dgn_msgs_build_") as build:
        env = dict(os.environ, AMENT_PREFIX_PATH=str(prefix))
        cfg = ["cmake", str(src), f"-DCMAKE_PREFIX_PATH={prefix}", f"-DCMAKE_INSTALL_PREFIX={prefix}",
               f"-DPython3_EXECUTABLE={sys.executable}", "-DBUILD_TESTING=OFF",
               f"-DPython3_INCLUDE_DIR={sysconfig.get_paths()['include']}"]
        for cmd in (cfg, ["make", f"-j{os.cpu_count() or 2}"], ["make", "install"]):
            proc = subprocess.run(cmd, cwd=build, env=env, stdout=out, stderr=subprocess.PIPE, text=True)
            if proc.returncode != 0:
                raise RuntimeError(f"{' '.join(cmd[:2])} failed while building {SCHEMA_PACKAGE}:\n"
                                   f"{proc.stderr[-3000:]}")
    stamp.parent.mkdir(parents=True, exist_ok=True)
    stamp.write_text(digest + "\n")
    return stamp


def main() -> int:
    force = "--force" in sys.argv
    stamp = build_interfaces(force=force, quiet="--verbose" not in sys.argv)
    print(f"{SCHEMA_PACKAGE} installed under {stamp.parents[2]}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
