#!/usr/bin/env bash
# GPU checks of issue 14 on one CUDA device, in at most about 8 minutes; prints one table at the end.
#
#   bash benchmarks/gpu_check.sh            # from the repository root, with the venv active or at .venv
#
# 1. tests/dpt/test_gpu.py (every DPT trainer path on cuda: copies, masks and the reset under each
#    outside policy, the allocation="auto" probe, resume, joint reasoning, PCGrad/CAGrad, the FSDP path
#    as a world of one rank over nccl, the exact top-K with one host sync per request and one per
#    DPT step's selection whatever the number of tasks; skipped without CUDA), tests/dpt/test_syncs.py
#    (the sync counts, device path forced on the CPU)
#    and tests/test_gpu_paths.py (merge/analyze --device cuda against the CPU, every method)
# 2. the paper-config motion model on cuda: training throughput (pretraining, batch 64) and batch-1
#    latency (the paper: 10.4 ms, 1.65 GFLOPs on an RTX 3090)
# 3. DPT step time on cuda (bench_dpt.py's model, default size)
# 4. merge/analyze --device cuda against --device cpu on the 220M Llama of bench_merge.py, when the
#    CLI has --device (issue 14 section 2); outputs compared tensor by tensor, bit for bit
set -euo pipefail
cd "$(dirname "$0")/.."
if [ -z "${VIRTUAL_ENV:-}" ] && [ -f .venv/bin/activate ]; then . .venv/bin/activate; fi
OUT="${GPU_CHECK_OUT:-$(mktemp -d)}"
export OUT
python - <<'PY' || { echo "gpu_check: no CUDA device; nothing to check"; exit 3; }
import sys, torch
sys.exit(0 if torch.cuda.is_available() else 1)
PY
nvidia-smi --query-gpu=name,memory.total --format=csv,noheader > "$OUT/gpu.txt" || true

timeout 150 python -m pytest tests/dpt/test_gpu.py tests/dpt/test_syncs.py -q -rs -p no:cacheprovider \
  | tee "$OUT/tests.txt" || echo "gpu_check: the DPT GPU tests failed (see $OUT/tests.txt)"
timeout 150 python -m pytest tests/test_gpu_paths.py -q -rs -p no:cacheprovider | tee "$OUT/tests_paths.txt" \
  || echo "gpu_check: tests/test_gpu_paths.py failed (see $OUT/tests_paths.txt)"

timeout 150 python - <<'PY'
import json, os, statistics, time, torch
from benchmarks.bench_motion import full_batch
from mergekit_dpt.motion import UnifiedMotionModel, preset
from mergekit_dpt.motion.data.samples import MotionBatch
from mergekit_dpt.motion.train import pretrain_steps

def sync_time(fn, repeats):
    times = []
    for _ in range(repeats):
        torch.cuda.synchronize(); start = time.perf_counter(); fn(); torch.cuda.synchronize()
        times.append(time.perf_counter() - start)
    return statistics.median(times)

batch = full_batch(64)
cuda = MotionBatch(batch.traj.cuda(), batch.valid.cuda())
torch.manual_seed(0)
model = UnifiedMotionModel(preset("paper")).cuda().train()
steps = pretrain_steps(model)
optims = [torch.optim.Adam(s.params, lr=1e-4) for s in steps]
def train():
    for step, opt in zip(steps, optims):
        model.zero_grad(set_to_none=True); step.loss(model, cuda).backward(); opt.step()
train()
per_batch = sync_time(train, 20)
model.eval()
one = MotionBatch(cuda.traj[:1], cuda.valid[:1])
with torch.no_grad():
    for _ in range(5): model(one)
    latency = sync_time(lambda: model(one), 100)
json.dump({"motion_train_samples_per_s": 64 / per_batch, "motion_latency_ms": 1e3 * latency},
          open(os.path.join(os.environ["OUT"], "motion.json"), "w"))
PY

timeout 150 python - <<'PY'
import json, os, statistics, time, torch
from benchmarks._bench_dpt_models import TinyLM, lm_loss, make_batches, reg_loss
from mergekit_dpt.dpt import DPTTrainer
torch.manual_seed(0)
model = TinyLM(512, 256, 4, 32)
batches = [(t.cuda(), y.cuda()) for t, y in make_batches(40, 32, 32, 512, seed=1)]
trainer = DPTTrainer(model, {"lm": lm_loss, "reg": reg_loss}, scope=r"^(embed|pos|encoder)",
                     allocation={"lm": 0.01, "reg": 0.01}, lr=1e-4, device="cuda", progress=False)
times, last = [], [0.0]
def on_step(info):
    torch.cuda.synchronize(); now = time.perf_counter(); times.append((info.phase, now - last[0])); last[0] = now
torch.cuda.synchronize(); last[0] = time.perf_counter()
trainer.fit(batches, epochs=1, on_step=on_step)
med = {p: 1e3 * statistics.median(t for q, t in times[2:] if q == p) for p in ("growth", "frozen")}
json.dump({"dpt_step_ms": med}, open(os.path.join(os.environ["OUT"], "dpt.json"), "w"))
PY

if dptmerge merge --help | grep -q -- "--device"; then
  timeout 200 python - <<'PY'
import json, os, subprocess, sys
from pathlib import Path
from benchmarks.bench_merge import build_models, parse_args
from mergekit_dpt.io import open_checkpoint
import torch
work = Path(os.environ["OUT"]) / "llama"
base, ft1, ft2 = build_models(parse_args(["--workdir", str(work)]))
same = {}
for method, extra in (("ties", ["--k", "20"]), ("sparse", ["--k", "10"])):
    outs = {}
    for dev in ("cpu", "cuda"):
        outs[dev] = work / f"{method}-{dev}.safetensors"
        subprocess.run(["dptmerge", "merge", "--method", method, *extra, "--base", str(base), str(ft1), str(ft2),
                        "-o", str(outs[dev]), "--device", dev], check=True, capture_output=True)
    with open_checkpoint(outs["cpu"]) as a, open_checkpoint(outs["cuda"]) as b:
        same[method] = all(torch.equal(a.get_tensor(k), b.get_tensor(k)) for k in a.keys())
reports = {dev: json.loads(subprocess.run(["dptmerge", "analyze", "--base", str(base), str(ft1), str(ft2), "--json",
                                           "--device", dev], check=True, capture_output=True, text=True).stdout)
           for dev in ("cpu", "cuda")}
reports["cpu"].pop("inputs", None); reports["cuda"].pop("inputs", None)
same["analyze"] = reports["cpu"].get("results") == reports["cuda"].get("results")
json.dump({"device_bit_identical": same}, open(os.path.join(os.environ["OUT"], "merge.json"), "w"))
PY
else
  echo '{"device_bit_identical": "dptmerge merge has no --device option yet"}' > "$OUT/merge.json"
fi

python - <<'PY'
import json, os
out = os.environ["OUT"]
rows = {}
for name in ("motion", "dpt", "merge"):
    path = os.path.join(out, f"{name}.json")
    if os.path.exists(path):
        rows.update(json.load(open(path)))
gpu = open(os.path.join(out, "gpu.txt")).read().strip() if os.path.exists(os.path.join(out, "gpu.txt")) else "?"
print(f"\n== gpu_check ({gpu}) ==")
print(f"{'check':<34} value")
for key, value in rows.items():
    print(f"{key:<34} {json.dumps(value)}")
print(f"(paper, RTX 3090: batch-1 latency 10.4 ms, 1.65 GFLOPs)  raw results in {out}")
PY
