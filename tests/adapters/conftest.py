"""The adapter tests build tiny Llama models and PEFT adapters: one torch thread is faster here."""

from __future__ import annotations

from tests.helpers import one_torch_thread  # noqa: F401  (autouse)
