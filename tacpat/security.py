"""Customer files are untrusted: paths they name stay inside the places named for input and output.

A job manifest names STLs; a job catalog names output STLs. Neither may make tacpat read or write
outside the folders the operator named (the manifest's folder plus ``limits.input_dirs`` for input,
``--out`` for output): ``..`` components and symbolic links are resolved first, and a path whose
real location is outside every allowed folder is refused with a reason naming the path.
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path

from tacpat.errors import TacpatError


def is_inside(path: str | Path, root: str | Path) -> bool:
    """True if ``path``, with ``..`` and every symlink resolved, lies in ``root`` (also resolved)."""
    real, base = Path(path).resolve(), Path(root).resolve()
    return real == base or base in real.parents


def resolve_inside(path: str | Path, roots: Iterable[str | Path], what: str, fix: str) -> Path:
    """``path`` resolved, if it lies in one of ``roots``; TacpatError naming it otherwise."""
    roots = [Path(r) for r in roots]
    if "\x00" in str(path):  # no file name holds one; the OS call would raise a bare ValueError
        raise TacpatError(f"{what} {str(path)!r} contains a NUL byte, which no file name can; {fix}")
    real = Path(path).resolve()
    if any(is_inside(real, r) for r in roots):
        return real
    allowed = ", ".join(str(r.resolve()) for r in roots)
    via = " (through a symbolic link)" if real != Path(path).absolute() and ".." not in Path(
        path).parts else ""
    raise TacpatError(f"{what} {path} resolves{via} to {real}, outside the allowed folder(s) "
                      f"{allowed}; {fix}")
