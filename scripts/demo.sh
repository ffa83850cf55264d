#!/usr/bin/env bash
# The main job (`make demo`): demonstrations -> motion-conditioned policy -> MPM -> rollouts.
#
# Every expensive product is cached under cache/demo/ and reused on the next run; an
# interrupted training resumes from its last checkpoint. Times are for this repository's
# 2-core CPU machine (docs/benchmarks.md); each long step shows a progress bar with its ETA.
set -euo pipefail
cd "$(dirname "$0")/.."

PHOENIX=".venv/bin/python -m phoenix.cli"
TASK=${DEMO_TASK:-Lift}
DEMOS=${DEMO_DEMOS:-200}
POLICY_STEPS=${DEMO_POLICY_STEPS:-6000}
TRIALS=${DEMO_TRIALS:-10}
CACHE=${DEMO_CACHE:-cache/demo}
RUNS=${DEMO_RUNS:-runs/demo}
mkdir -p "$CACHE" "$RUNS"

data="$CACHE/${TASK}_${DEMOS}_perturbed_probes.hdf5"
policy="$CACHE/policy_cpu_${TASK}_${DEMOS}demos_${POLICY_STEPS}steps"
mpm_data="$CACHE/mpm_data_${TASK}_${DEMOS}demos_every_step"
mpm="$CACHE/mpm_cpu_${TASK}_${DEMOS}demos_every_step"

step() { printf '\n== %s\n' "$*"; }

if [[ ! -f "$data.done" ]]; then
  step "1/5 collecting $DEMOS perturbed expert demos of $TASK with probes (about 10 min on 2 cores)"
  $PHOENIX demos collect --task "$TASK" --n "$DEMOS" --workers 2 --cameras agentview \
    --noise 0.2 --perturb 0.05 --probe 0.3 --out "$data" --overwrite
  touch "$data.done"
else
  step "1/5 demos: cached in $data"
fi
$PHOENIX demos inspect "$data" --contact-sheet "$RUNS/${TASK}_demo0.png"

if [[ ! -f "$policy/.done" ]]; then
  resume=()
  [[ -f "$policy/config.json" ]] && resume=(--resume)
  step "2/5 training the cpu policy, $POLICY_STEPS steps (about 35 min on 2 cores; Ctrl-C keeps a resumable checkpoint)"
  $PHOENIX train policy --data "$data" --out "$policy" --preset cpu --steps "$POLICY_STEPS" "${resume[@]}"
  touch "$policy/.done"
else
  step "2/5 policy: cached in $policy"
fi

if [[ ! -f "$mpm/.done" ]]; then
  step "3/5 building and training the cpu MPM (15-20 min on 2 cores)"
  # Every step a training frame (held-out stays the 5 Hz ticks): 4x the frames, measured worth it.
  $PHOENIX data mpm --demos "$data" --out "$mpm_data" --train-stride 1 --overwrite
  resume=(--overwrite)
  [[ -d "$mpm/checkpoints" ]] && resume=(--resume)
  $PHOENIX train mpm --data "$mpm_data" --out "$mpm" --preset cpu "${resume[@]}"
  touch "$mpm/.done"
else
  step "3/5 MPM: cached in $mpm"
fi

mkdir -p "$RUNS/eval"
step "4/5 $TRIALS rollouts with oracle instructions (the policy's ceiling)"
$PHOENIX eval policy --checkpoint "$policy" --task "$TASK" --trials "$TRIALS" --out "$RUNS/eval" | tee "$RUNS/eval/oracle.txt"

step "5/5 the same $TRIALS rollouts with the MPM's instructions (motion-conditioned, no correction)"
$PHOENIX eval policy --checkpoint "$policy" --task "$TASK" --trials "$TRIALS" --out "$RUNS/eval" \
  --instructions mpm --mpm "$mpm/model" | tee "$RUNS/eval/mpm.txt"

step "summary ($TASK, $TRIALS trials, same seeds)"
grep -h "instruction success" "$RUNS/eval/oracle.txt" "$RUNS/eval/mpm.txt"
echo "videos and per-trial CSVs: $RUNS/eval/"
