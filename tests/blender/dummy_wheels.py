"""Tiny valid wheels for tests that exercise pip offline (the installer, the wheel bundling)."""
import base64
import hashlib
import pathlib
import zipfile


def make_wheel(folder: pathlib.Path, name: str, version: str, tag: str = "py3-none-any", files=None) -> pathlib.Path:
    """A wheel of package ``name`` (a one-file package unless ``files`` maps archive paths to text)."""
    files = dict(files or {f"{name}/__init__.py": f'__version__ = "{version}"\n'})
    info = f"{name}-{version}.dist-info"
    files[f"{info}/METADATA"] = f"Metadata-Version: 2.1\nName: {name}\nVersion: {version}\n"
    files[f"{info}/WHEEL"] = f"Wheel-Version: 1.0\nGenerator: hifi3d-test\nRoot-Is-Purelib: true\nTag: {tag}\n"
    lines = []
    for path, text in files.items():
        digest = base64.urlsafe_b64encode(hashlib.sha256(text.encode()).digest()).rstrip(b"=").decode()
        lines.append(f"{path},sha256={digest},{len(text.encode())}")
    files[f"{info}/RECORD"] = "\n".join(lines + [f"{info}/RECORD,,"]) + "\n"
    path = folder / f"{name}-{version}-{tag}.whl"
    with zipfile.ZipFile(path, "w") as zf:
        for archive_path, text in files.items():
            zf.writestr(archive_path, text)
    return path
