"""The DPT tests train tiny models: one torch thread is faster and immune to a busy machine."""

from __future__ import annotations

from tests.helpers import one_torch_thread  # noqa: F401  (autouse)
