"""PEFT LoRA adapters as task vectors, and task vectors written back as PEFT adapters.

```python
from mergekit_dpt.adapters import is_adapter, open_adapter, save_lora
is_adapter(path)                       # a PEFT adapter folder or weight file (by its config and names)
store = open_adapter(path, base)       # the deltas over every floating tensor of `base` (checkpoint protocol)
report = save_lora(vector, base, "adapter/", rank=16)   # low-rank extraction into a PEFT folder
```
"""

from __future__ import annotations

from mergekit_dpt.adapters.config import AdapterConfig, is_adapter
from mergekit_dpt.adapters.store import ADAPTER_METADATA_KEY, LoraStore, open_adapter
from mergekit_dpt.adapters.write import LoraReport, save_lora

__all__ = ["ADAPTER_METADATA_KEY", "AdapterConfig", "LoraReport", "LoraStore", "is_adapter", "open_adapter",
           "save_lora"]
