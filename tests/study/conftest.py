"""Study tests train tiny models on one thread (and restore torch's thread count afterwards)."""

from __future__ import annotations

from tests.helpers import one_torch_thread  # noqa: F401  (autouse)
