#!/usr/bin/env bash
# Every stage and the hot-loop benchmarks on a GPU, in one prepared run (issue 17 item 3).
#
#   bench/gpu.sh                      # on a CUDA machine: DEVICE=cuda, about 3-4 minutes on an H100
#   DEVICE=cpu BUDGET=tiny bench/gpu.sh   # the script itself, anywhere, in a few minutes
#
# Run from the repository root. It writes (at most 8 files, flat, JSON unless named otherwise)
# under $OUT (default ./bench-out):
#   bench-train.json bench-mpc.json bench-evaluate.json bench-combo.json
#       `pldmm bench train|mpc|evaluate|combo --device $DEVICE --json`
#   pipeline-quickstart.json   `pldmm run pipelines/quickstart.toml --json` with small --sets,
#       the oracle, the four dynamics-model baselines and PPO added, on $DEVICE (CartPole:
#       random-shooting MPC, discrete actions)
#   pipeline-point_robot.json  the same for pipelines/point_robot_quick.toml with PPO, COMBO,
#       FOCAL, MACAW and MerPO (continuous actions: CEM)
#   summary.json               the machine (python, torch, CUDA, GPU name), each step's exit
#       code and seconds, and the check that every tensor file in the lake holds CPU tensors
#   log.txt                    everything the steps printed on stderr
#
# Which Python: $PY if set; else ./.venv/bin/python when its torch can use $DEVICE (a venv made
# by `make venv` holds the CPU build of torch, so it serves DEVICE=cpu); else `python3` (the
# device machine's image has a CUDA build of torch). A machine without internet cannot run
# `make venv` (it installs from PyPI), and the project's .venv (gigabytes) is too big to carry:
# on such a machine the packages the image lacks (gymnasium, mujoco, stable-baselines3, minari
# and theirs) come from wheels in ./.whl, made beforehand on a machine with PyPI by
# `bench/gpu-wheels.sh`, and installed offline into a folder of their own. The project itself
# runs from this working tree (PYTHONPATH), its metadata installed beside the wheels.
set -u -o pipefail

DEVICE=${DEVICE:-cuda}
BUDGET=${BUDGET:-$([ "$DEVICE" = cpu ] && echo tiny || echo gpu)}
OUT=${OUT:-bench-out}
LAKE=${LAKE:-$(mktemp -d)/lake}
SITE=${SITE:-/tmp/pldmm-site}
SETTING=${SETTING:-halfcheetah_mass}
mkdir -p "$OUT"
LOG="$OUT/log.txt"
: >"$LOG"
export PYTHONUNBUFFERED=1

say() { echo "gpu.sh: $*" | tee -a "$LOG" >&2; }

# ----- the interpreter and the packages ----------------------------------------------------
if [ -z "${PY:-}" ]; then
  PY=python3
  if [ -x .venv/bin/python ] && .venv/bin/python -c "
import sys, torch
sys.exit(0 if '$DEVICE' == 'cpu' or torch.cuda.is_available() else 1)" 2>/dev/null; then
    PY=.venv/bin/python
  fi
fi
export PYTHONPATH="$PWD${PYTHONPATH:+:$PYTHONPATH}"
if [ -d .whl ] && ls .whl/*.whl >/dev/null 2>&1; then
  say "installing the carried wheels of .whl into $SITE (offline)"
  "$PY" -m pip install -q --no-index --no-deps --no-compile --no-cache-dir --upgrade \
    --target "$SITE" .whl/*.whl >>"$LOG" 2>&1 || { say "the carried wheels did not install"; exit 2; }
  export PYTHONPATH="$PYTHONPATH:$SITE"
fi
if ! "$PY" -c "import gymnasium, mujoco, stable_baselines3, minari, pyarrow, h5py, typer, rich" 2>>"$LOG"; then
  say "$PY lacks the project's packages: make them with bench/gpu-wheels.sh (carry .whl), or set PY"
  exit 2
fi
if ! "$PY" -c "from importlib.metadata import version; version('pldmm-offline')" 2>/dev/null; then
  # the stages record the project's version: its metadata, built offline from this tree
  "$PY" -m pip install -q --no-index --no-deps --no-build-isolation --no-cache-dir \
    --target "$SITE" . >>"$LOG" 2>&1 || { say "the project's metadata did not install"; exit 2; }
  export PYTHONPATH="$PYTHONPATH:$SITE"
fi
if ! why=$("$PY" - "$DEVICE" 2>&1 <<'EOF'
import sys
from pldmm_offline.device import DeviceError, runtime_device
try:
    runtime_device(sys.argv[1])
except DeviceError as e:
    sys.exit(f"DEVICE={e}")
EOF
); then
  say "${why##*$'\n'}"  # the last line: the device's refusal, or the import's error
  exit 2
fi
PLDMM=("$PY" -m pldmm.cli.app)

# ----- budgets --------------------------------------------------------------------------------
if [ "$BUDGET" = tiny ]; then  # the script's own check on a laptop's CPU
  TRAIN=(--steps 2) MPC=() EVAL=(--episodes 1 --episodes 4 --steps 1 --rounds 1)
  COMBO=(--updates 3 --rollout-batch 500)
  SETS=(
    behavior.timesteps=300 collect.train_trajectories=3 collect.test_trajectories=2
    train.steps=10 train.batch_size=32 evaluate.prediction_repeats=2 evaluate.mpc_episodes=1
    evaluate.mpc_repeats=1 evaluate.candidates=8 evaluate.horizon=3 evaluate.max_episode_steps=20
    ppo.timesteps=64 ppo.num_envs=4 ppo.n_steps=16 ppo.batch_size=32 ppo.eval_episodes=1
    ppo.eval_repeats=1
  )
  QUICK=(oracle.steps=5 baselines.steps=5 baselines.batch_size=16)
  POINT=(
    evaluate.elites=4 evaluate.iterations=2 combo.steps=4 combo.rollout_every=2
    combo.rollout_batch=16 combo.eval_every=4 combo.batch_size=32 focal.steps=3
    focal.encoder_steps=2 focal.batch_size=16 focal.eval_every=3 focal.eval_episodes=1
    macaw.steps=2 macaw.batch_size=16 macaw.eval_every=2 macaw.eval_episodes=1
    merpo.model_steps=3 merpo.model_hidden=16 merpo.members=2 merpo.steps=2 merpo.inner_steps=1
    merpo.adapt_steps=2 merpo.bc_steps=2 merpo.hidden=16 merpo.layers=1 merpo.batch_size=16
    merpo.model_batch=16 merpo.context_size=8 merpo.rollout_batch=16 merpo.rollout_every=1
    merpo.eval_every=2 merpo.eval_episodes=1 merpo.latent_steps=2
  )
else  # a GPU: the benchmarks' defaults, the pipelines at minutes
  TRAIN=(--steps 100) MPC=() EVAL=(--episodes 1 --episodes 100 --steps 3 --rounds 2) COMBO=()
  SETS=(
    behavior.timesteps=5000 collect.train_trajectories=10 collect.test_trajectories=5
    train.steps=1000 evaluate.prediction_repeats=20 evaluate.mpc_episodes=4
    evaluate.mpc_repeats=2 evaluate.max_episode_steps=100 ppo.timesteps=4096 ppo.eval_episodes=4
    ppo.eval_repeats=1
  )
  QUICK=(oracle.steps=500 baselines.steps=300)
  POINT=(
    combo.steps=200 combo.eval_every=100 focal.steps=200 focal.encoder_steps=100
    focal.eval_every=100 macaw.steps=100 macaw.eval_every=50 merpo.model_steps=200
    merpo.steps=50 merpo.adapt_steps=50 merpo.bc_steps=50 merpo.eval_every=50
  )
fi
BASELINES='baselines.methods=["vanilla_cadm","pets_cadm","persim","persim_m"]'

# ----- the steps -------------------------------------------------------------------------------
STEPS_JSON=""
step() {  # step NAME OUTFILE COMMAND...: run, record its exit code and seconds
  local name=$1 file=$2
  shift 2
  say "$name: $*"
  local t0=$SECONDS
  "$@" >"$OUT/$file" 2>>"$LOG"
  local rc=$?
  STEPS_JSON+="\"$name\": {\"rc\": $rc, \"seconds\": $((SECONDS - t0)), \"file\": \"$file\"},"
  [ $rc -eq 0 ] || say "$name failed with exit code $rc (log.txt)"
}

step bench-train bench-train.json "${PLDMM[@]}" bench train --setting "$SETTING" "${TRAIN[@]}" \
  --device "$DEVICE" --json
step bench-mpc bench-mpc.json "${PLDMM[@]}" bench mpc --setting "$SETTING" "${MPC[@]}" \
  --device "$DEVICE" --json
step bench-evaluate bench-evaluate.json "${PLDMM[@]}" bench evaluate --setting "$SETTING" \
  "${EVAL[@]}" --device "$DEVICE" --json
step bench-combo bench-combo.json "${PLDMM[@]}" bench combo --setting "$SETTING" "${COMBO[@]}" \
  --device "$DEVICE" --json
sets() { for s in "$@"; do printf -- '--set\n%s\n' "$s"; done; }
mapfile -t QS < <(sets pipeline.device="$DEVICE" "${SETS[@]}" "${QUICK[@]}" "$BASELINES")
step pipeline-quickstart pipeline-quickstart.json "${PLDMM[@]}" run pipelines/quickstart.toml \
  --lake "$LAKE" -q --json "${QS[@]}"
mapfile -t PS < <(sets pipeline.device="$DEVICE" "${SETS[@]}" "${POINT[@]}")
step pipeline-point_robot pipeline-point_robot.json "${PLDMM[@]}" run \
  pipelines/point_robot_quick.toml --lake "$LAKE" -q --json "${PS[@]}"

# ----- the machine, the lake's tensors, the summary -----------------------------------------
"$PY" - "$OUT/summary.json" "$LAKE" "$DEVICE" "$BUDGET" "{${STEPS_JSON%,}}" <<'EOF' 2> >(tee -a "$LOG" >&2)
import json, pathlib, platform, sys
import torch
out, lake, device, budget, steps = sys.argv[1:]
def tensors(obj):
    if isinstance(obj, torch.Tensor):
        yield obj
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from tensors(v)
    elif isinstance(obj, (list, tuple)):
        for v in obj:
            yield from tensors(v)
files = sorted(p for p in pathlib.Path(lake).rglob("*.pt") if "/_work/" not in str(p))
off_cpu = [str(p.relative_to(lake)) for p in files
           if any(t.device.type != "cpu" for t in tensors(torch.load(p, weights_only=True)))]
doc = {
    "device": device, "budget": budget, "python": platform.python_version(),
    "torch": torch.__version__, "cuda": torch.version.cuda,
    "gpu": torch.cuda.get_device_name(0) if torch.cuda.is_available() else None,
    "steps": json.loads(steps), "lake": lake,
    "lake_tensor_files": len(files), "lake_tensor_files_off_cpu": off_cpu,
}
pathlib.Path(out).write_text(json.dumps(doc, indent=2))
failed = [n for n, s in doc["steps"].items() if s["rc"] != 0]
print(f"gpu.sh: {len(doc['steps']) - len(failed)}/{len(doc['steps'])} steps passed on {device}"
      f" ({doc['gpu'] or 'no GPU'}); {len(files)} tensor files in the lake, "
      f"{len(off_cpu)} off the CPU", file=sys.stderr)
sys.exit(1 if failed or off_cpu else 0)
EOF
