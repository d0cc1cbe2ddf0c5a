"""Validate and build the HiFi 3D extension zips with the extension CLI that ships in the bpy wheel.

    .venv/bin/python tools/build_extension.py [--output-dir dist] [--find-links DIR] [--platform linux-x64 ...]

One zip per manifest platform, each with the cp311 wheels of every runtime dependency except torch
(``BUNDLED``; numpy comes with Blender, torch is installed on demand from the preferences). The
pinned wheels are pip-downloaded into ./wheels/ (``--find-links DIR``: from that folder only, offline)
and listed in the manifest of a staging copy of the source tree (the files git tracks or would
track, so caches and virtual environments never leak in): the committed manifest never references
wheels that are not in the repository. Exits non-zero if a download, validation or the build fails.
"""
from __future__ import annotations

import argparse
import importlib.util
import pathlib
import re
import shutil
import subprocess
import sys
import tempfile

REPO_ROOT = pathlib.Path(__file__).resolve().parents[1]
# Distribution -> the top-level module the runtime imports from it.
BUNDLED = {"scipy": "scipy", "xatlas": "xatlas", "pymeshlab": "pymeshlab", "pillow": "PIL", "plyfile": "plyfile"}
PYTHON_TAG = "311"
# pip --platform needs exact wheel tags; these cover the tags the pinned releases publish.
PIP_PLATFORM_TAGS = {
    "linux-x64": ["manylinux_2_35_x86_64", "manylinux_2_34_x86_64", "manylinux_2_31_x86_64", "manylinux_2_28_x86_64",
                  "manylinux_2_27_x86_64", "manylinux_2_17_x86_64", "manylinux2014_x86_64"],
    "linux-arm64": ["manylinux_2_28_aarch64", "manylinux_2_17_aarch64", "manylinux2014_aarch64"],
    "windows-x64": ["win_amd64"],
    "windows-arm64": ["win_arm64"],
    "macos-x64": ["macosx_10_14_x86_64", "macosx_10_15_x86_64", "macosx_11_0_x86_64", "macosx_12_0_x86_64",
                  "macosx_13_0_x86_64", "macosx_14_0_x86_64"],
    "macos-arm64": ["macosx_11_0_arm64", "macosx_12_0_arm64", "macosx_13_0_arm64", "macosx_14_0_arm64",
                    "macosx_15_0_arm64"],
}
_STAGE_IGNORED = (".git", ".venv", "__pycache__", ".pytest_cache", ".hypothesis", "build", "dist", "wheels", "out")


def extension_cli() -> pathlib.Path:
    """``blender_ext.py`` inside the installed bpy wheel (a stdlib-only script)."""
    spec = importlib.util.find_spec("bpy")
    if spec is None or not spec.submodule_search_locations:
        sys.exit("the bpy wheel is not installed in this Python; run tools/env.sh first")
    for root in spec.submodule_search_locations:
        found = sorted(pathlib.Path(root).glob("*/scripts/addons_core/bl_pkg/cli/blender_ext.py"))
        if found:
            return found[-1]
    sys.exit("blender_ext.py was not found inside the bpy package")


def run_cli(*args) -> None:
    command = [sys.executable, str(extension_cli()), *map(str, args)]
    print("$", " ".join(command), flush=True)
    if subprocess.run(command).returncode != 0:
        sys.exit(f"extension {args[0]} failed")


def manifest_value(text: str, key: str) -> str:
    return re.search(rf'^{key}\s*=\s*"([^"]*)"', text, re.M).group(1)


def manifest_list(text: str, key: str) -> list:
    match = re.search(rf'^{key}\s*=\s*\[(.*?)\]', text, re.S | re.M)
    return re.findall(r'"([^"]+)"', match.group(1)) if match else []


def set_manifest_list(text: str, key: str, values: list) -> str:
    """Replace (or add, before the first table) the top-level ``key = [...]`` line."""
    line = f"{key} = [\n" + "".join(f'  "{v}",\n' for v in values) + "]"
    text = re.sub(rf'^{key}\s*=\s*\[.*?\]\n?', "", text, flags=re.S | re.M)
    head, sep, tail = text.partition("\n[")
    return f"{head.rstrip()}\n{line}\n{sep}{tail}" if sep else f"{text.rstrip()}\n{line}\n"


def source_files(root: pathlib.Path) -> list:
    """Files git tracks or would track (honours .gitignore); a plain walk when there is no git."""
    try:
        out = subprocess.run(["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=root, check=True,
                             capture_output=True).stdout.decode()
        return [p for p in out.split("\0") if p and (root / p).is_file()]
    except (OSError, subprocess.CalledProcessError):
        return [str(p.relative_to(root)) for p in root.rglob("*")
                if p.is_file() and not set(p.relative_to(root).parts) & set(_STAGE_IGNORED)]


def stage_source(stage: pathlib.Path) -> None:
    for rel in source_files(REPO_ROOT):
        dest = stage / rel
        dest.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO_ROOT / rel, dest)


def pinned(package: str) -> str:
    """``package==version`` from requirements.txt (one place pins every dependency)."""
    for line in (REPO_ROOT / "requirements.txt").read_text().splitlines():
        name = re.split(r"[=<>!~ ]", line.strip(), maxsplit=1)[0]
        if name.lower() == package.lower():
            return line.split("#")[0].strip()
    sys.exit(f"{package} is not pinned in requirements.txt")


def download_wheels(platforms, wheel_dir: pathlib.Path, find_links=None) -> list:
    """pip-download the bundled packages (no dependencies: numpy comes with Blender) per platform,
    from the configured index or, offline, from the ``find_links`` folder only."""
    wheel_dir.mkdir(exist_ok=True)
    names = set()
    for platform in platforms:
        if platform not in PIP_PLATFORM_TAGS:
            sys.exit(f"no pip platform tags known for manifest platform '{platform}'")
        command = [sys.executable, "-m", "pip", "download", "--only-binary=:all:", "--no-deps",
                   "--python-version", PYTHON_TAG, "--implementation", "cp", "--abi", f"cp{PYTHON_TAG}",
                   "--dest", str(wheel_dir), "--disable-pip-version-check"]
        for tag in PIP_PLATFORM_TAGS[platform]:
            command += ["--platform", tag]
        if find_links is not None:
            command += ["--no-index", "--find-links", str(find_links)]
        command += [pinned(p) for p in sorted(BUNDLED)]
        print("$", " ".join(command), flush=True)
        if subprocess.run(command).returncode != 0:
            sys.exit(f"downloading wheels for {platform} failed (see pip's message above)")
        names |= {p.name for p in wheel_dir.glob("*.whl") if _wheel_matches(p.name, platform)}
    return sorted(names)


def _wheel_matches(filename: str, platform: str) -> bool:
    """Whether a downloaded wheel is one of ours, for cp311 (or pure Python) and this platform."""
    parts = filename[:-4].split("-")
    python, platforms = set(parts[-3].split(".")), set(parts[-1].split("."))
    return (parts[0].lower() in BUNDLED and bool(python & {f"cp{PYTHON_TAG}", "py3"})
            and bool(platforms & {"any", *PIP_PLATFORM_TAGS[platform]}))


def build(output_dir: pathlib.Path, platforms=None, find_links=None, wheel_dir: pathlib.Path = REPO_ROOT / "wheels",
          bundle_wheels: bool = True) -> list:
    """Stage, validate and build; returns the zip paths. Wheels are downloaded into ``wheel_dir``.
    ``bundle_wheels=False`` (fast tests only, no command-line flag) gives zips that work only where
    the dependencies are already installed: never ship them."""
    output_dir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="hifi3d-build-") as tmp:
        stage = pathlib.Path(tmp) / "hifi3d"
        stage_source(stage)
        manifest_path = stage / "blender_manifest.toml"
        manifest = manifest_path.read_text()
        manifest_platforms = manifest_list(manifest, "platforms")
        chosen = list(platforms or manifest_platforms)
        if set(chosen) - set(manifest_platforms):
            sys.exit(f"platforms {sorted(set(chosen) - set(manifest_platforms))} are not in the manifest")
        if chosen != manifest_platforms:
            manifest = set_manifest_list(manifest, "platforms", chosen)
        if bundle_wheels:
            wheels = download_wheels(chosen, wheel_dir, find_links)
            (stage / "wheels").mkdir()
            for name in wheels:
                shutil.copy2(wheel_dir / name, stage / "wheels" / name)
            manifest = set_manifest_list(manifest, "wheels", [f"./wheels/{name}" for name in wheels])
        manifest_path.write_text(manifest)
        run_cli("validate", stage)
        run_cli("build", "--source-dir", stage, "--output-dir", output_dir.resolve(), "--split-platforms")
        stem = f"{manifest_value(manifest, 'id')}-{manifest_value(manifest, 'version')}"
        zips = [output_dir / f"{stem}-{platform.replace('-', '_')}.zip" for platform in chosen]
        for path in zips:
            run_cli("validate", path)
    return zips


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--output-dir", type=pathlib.Path, default=REPO_ROOT / "dist")
    parser.add_argument("--find-links", type=pathlib.Path, default=None,
                        help="take the wheels from this folder only (offline builds); default: the package index")
    parser.add_argument("--platform", action="append", dest="platforms",
                        help="build only these manifest platforms (repeatable); default: all of them")
    args = parser.parse_args(argv)
    for path in build(args.output_dir, args.platforms, args.find_links):
        print(f"built {path} ({path.stat().st_size / 2**20:.1f} MiB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
