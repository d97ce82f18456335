"""Tool version and the provenance record written into every output's metadata."""

from __future__ import annotations

import json
import os
import sys
import time
from collections.abc import Mapping
from typing import Any

METADATA_KEY = "mergekit_dpt"  # safetensors metadata key holding the JSON provenance record


def tool_version() -> str:
    """The installed version of the ``mergekit-dpt`` distribution."""
    from importlib import metadata  # about 0.1 s to import: only when an output is written

    try:
        return metadata.version("mergekit-dpt")
    except metadata.PackageNotFoundError:  # running from a source tree that is not installed
        return "0+unknown"


def command_line() -> str:
    """The command that made an output, with the tool named by its name, not its install path."""
    if not sys.argv or not sys.argv[0]:
        return ""
    tool = os.path.basename(sys.argv[0])
    if tool in ("__main__.py", "-m", "-c") or (tool.endswith(".py") and "mergekit_dpt" in sys.argv[0]):
        tool = "dptmerge"
    return " ".join([tool, *sys.argv[1:]])


def provenance(kind: str, **fields: Any) -> dict[str, str]:
    """A safetensors metadata dict: ``{"mergekit_dpt": json}`` plus ``format: pt``.

    ``kind`` says what the file is (``task_vector``, ``merge``, ``material``, ``mask``, ...); the
    other fields (inputs, parameters, seed, ...) must be JSON-serialisable.
    """
    record: dict[str, Any] = {
        "kind": kind,
        "tool": "mergekit_dpt",
        "version": tool_version(),
        "command": command_line(),
        "created": created(),
    }
    record.update(fields)
    return {"format": "pt", METADATA_KEY: json.dumps(record, sort_keys=True, default=str)}


def created() -> str:
    """The creation time, UTC to the second; ``SOURCE_DATE_EPOCH`` (reproducible builds) fixes it."""
    epoch = os.environ.get("SOURCE_DATE_EPOCH", "")
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime(int(epoch) if epoch.isdigit() else None))


def read_provenance(meta: Mapping[str, str]) -> dict[str, Any] | None:
    """The provenance record of a file's metadata, or ``None`` if it has none."""
    raw = meta.get(METADATA_KEY)
    if raw is None:
        return None
    try:
        value = json.loads(raw)
    except (json.JSONDecodeError, RecursionError):  # metadata is untrusted text
        return None
    return value if isinstance(value, dict) else None


def base_identity(reader: Any) -> dict[str, Any]:
    """What a task-vector file records about its base, to recognise it later."""
    return {
        "path": str(reader.path),
        "name": os.path.basename(os.fspath(reader.path)),
        "num_params": reader.num_params(),
        "header_sha256": reader.header_sha256(),
        "fingerprint": reader.fingerprint(),
    }
