"""Telling a corrupt PyTorch file from an unsafe one, after ``torch.load(weights_only=True)`` failed.

torch reports both with exceptions whose text varies by version, so the pickle itself is read with
:func:`pickletools.genops`, which decodes opcodes without executing any: a pickle that does not
decode (random bytes, a cut file) is *corrupt*; one that decodes and imports a Python object outside
torch's weights-only allowlist (``os.system``, a ``nn.Module`` class) is *unsafe*. Nothing here ever
unpickles.

A zip checkpoint (``torch.save`` since 1.6) holds one pickle, ``<archive>/data.pkl``. A legacy file
is up to five pickles in a row (magic number, protocol, system info, the object, storage keys)
followed by raw storage bytes.
"""

from __future__ import annotations

import pickletools
import zipfile
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import IO

LEGACY_PICKLES = 5
_IMPORTS = frozenset(("GLOBAL", "INST"))  # argument "module name"
_EXTENSIONS = frozenset(("EXT1", "EXT2", "EXT4"))  # objects from the copyreg extension registry
_STRINGS = frozenset(("SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "UNICODE", "SHORT_BINSTRING", "BINSTRING"))


@dataclass(frozen=True)
class PickleScan:
    """What the opcodes of a checkpoint's pickles say, without running them.

    ``imports``: the ``module.name`` of every object imported by the pickles that decoded to their
    STOP; ``error``: why decoding failed (``None`` when every pickle present decoded).
    """

    imports: tuple[str, ...]
    error: str | None


def scan_checkpoint(path: Path, is_zip: bool) -> PickleScan:
    """Scan the pickle(s) of the PyTorch file ``path`` (never raises)."""
    try:
        if is_zip:
            return _scan_zip(path)
        with open(path, "rb") as stream:
            return scan_stream(stream, LEGACY_PICKLES)
    except Exception as exc:  # an unreadable file is as corrupt as an undecodable one
        return PickleScan((), _describe(exc))


def _scan_zip(path: Path) -> PickleScan:
    try:
        with zipfile.ZipFile(path) as archive:
            names = [n for n in archive.namelist() if n == "data.pkl" or n.endswith("/data.pkl")]
            if not names:
                return PickleScan((), "the zip archive holds no data.pkl")
            with archive.open(min(names, key=len)) as stream:
                return scan_stream(stream, 1)
    except (zipfile.BadZipFile, zipfile.LargeZipFile, OSError, EOFError, ValueError) as exc:
        return PickleScan((), f"not a readable zip archive: {_describe(exc)}")


def scan_stream(stream: IO[bytes], count: int) -> PickleScan:
    """Decode up to ``count`` pickles in a row from ``stream``; stops cleanly at the end of the stream."""
    imports: list[str] = []
    for number in range(1, count + 1):
        if number > 1 and not _has_more(stream):
            break
        try:
            imports += pickle_imports(pickletools.genops(stream))
        except Exception as exc:  # genops raises ValueError for a bad opcode or a cut argument
            where = f"pickle {number}: " if count > 1 else ""
            return PickleScan(tuple(imports), f"{where}{_describe(exc)}")
    return PickleScan(tuple(imports), None)


def pickle_imports(ops: Iterable[tuple[pickletools.OpcodeInfo, object, int | None]]) -> list[str]:
    """``module.name`` of every object one pickle's opcodes import (GLOBAL, INST, STACK_GLOBAL, EXT*)."""
    found: list[str] = []
    strings: list[str] = []  # the last string pushes: STACK_GLOBAL takes module and name from the stack
    for opcode, arg, _ in ops:
        name = opcode.name
        if name in _IMPORTS:
            found.append(str(arg).replace(" ", ".", 1))
        elif name == "STACK_GLOBAL":
            found.append(".".join(strings[-2:]) if len(strings) >= 2 else "an object named on the pickle stack")
        elif name in _EXTENSIONS:
            found.append(f"copyreg extension {arg}")
        elif name in _STRINGS:
            strings = [*strings[-1:], str(arg)]
    return found


def unsafe_imports(imports: Iterable[str]) -> list[str]:
    """The imports outside torch's weights-only allowlist (those it refuses to load)."""
    allowed = allowed_imports()
    return [name for name in imports if name not in allowed and _builtin_alias(name) not in allowed]


def allowed_imports() -> frozenset[str]:
    """The ``module.name`` torch's weights-only unpickler accepts (its private table, when present)."""
    try:
        from torch import _weights_only_unpickler

        return frozenset(_weights_only_unpickler._get_allowed_globals())
    except (ImportError, AttributeError, TypeError):  # pragma: no cover - a torch without the table
        return frozenset({"collections.OrderedDict", "torch._utils._rebuild_tensor_v2",
                          "torch._utils._rebuild_parameter", "torch.FloatStorage"})


def _builtin_alias(name: str) -> str:
    """Protocol-2 pickles name builtins ``__builtin__.set``; torch's table says ``builtins.set``."""
    return "builtins." + name.removeprefix("__builtin__.") if name.startswith("__builtin__.") else name


def _has_more(stream: IO[bytes]) -> bool:
    position = stream.tell()
    more = bool(stream.read(1))
    stream.seek(position)
    return more


def _describe(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0] if text else 'no details'}"[:200]
