#!/usr/bin/env bash
# The main job (`make demo`): demonstrations -> motion-conditioned policy -> MPM -> correction
# data -> MCM -> a DAgger round for the MCM -> the four servers, and rollouts through them with
# MPM-alone, Phoenix (MPM + MCM) and oracle instructions on the same seeds.
#
# Every expensive product is cached under cache/demo/ and reused on the next run; an
# interrupted training resumes from its last checkpoint. Times are for this repository's
# 2-core CPU machine (docs/benchmarks.md); each long step shows a progress bar with its ETA.
set -euo pipefail
cd "$(dirname "$0")/.."

PHOENIX=".venv/bin/python -m phoenix.cli"
TASK=${DEMO_TASK:-Stack_D0}
# Stack_D0's default is its best measured recipe: 60 demos, the MPM through the wrist camera, 160
# online correction episodes, the MCM shown the last 3 instructions that ran and calibrated. At 80
# online episodes three fresh builds closed 75%, 20% and none of their gap between the MPM alone
# and the oracle. On the build that closed none (session 34), twice the records closed 62% of it
# on the same 50 seeds either way: 80 more online episodes, 88% against the MPM alone's 72%, or a
# DAgger round of 80 Phoenix episodes with the MCM retrained from scratch, also 88%, which costs a
# second MCM training and slower rollouts, the MCM asked at every tick. Over 100 seeds the online
# MCM closed 24% (81% against 76%; session 35, docs/benchmarks.md).
# Other tasks keep the recipe they were measured with: 200 demos, the MPM through agentview, 80
# online episodes, the paper's question, a DAgger round of 40 rollouts fine-tuning the MCM, and
# no expert source: on Coffee_D0 its "no failure" ticks held the MCM's recall at 14% (56%
# without), and Phoenix reached 84% without it against 72% with it, the MPM alone 34% and the
# oracle 98% on the same 50 seeds (docs/benchmarks.md, session 38).
case "$TASK" in
  Stack_D0) default_demos=60 default_camera=robot0_eye_in_hand default_online=160 default_history=3 default_calibrate=1 default_dagger=0 default_dagger_training=retrain default_expert=40 ;;
  *) default_demos=200 default_camera=agentview default_online=80 default_history=0 default_calibrate=0 default_dagger=40 default_dagger_training=finetune default_expert=0 ;;
esac
DEMOS=${DEMO_DEMOS:-$default_demos}
POLICY_STEPS=${DEMO_POLICY_STEPS:-6000}
TRIALS=${DEMO_TRIALS:-10}
MAX_STEPS=${DEMO_MAX_STEPS:-}  # cut the final evaluation's episodes here (a smoke run); unset: the task's horizon
CORRECTION_EPISODES=${DEMO_CORRECTION_EPISODES:-$default_online}
EXPERT_DEMOS=${DEMO_EXPERT_DEMOS:-$default_expert}  # demos whose ticks join the correction data as "no failure" (0: online only)
DAGGER_EPISODES=${DEMO_DAGGER_EPISODES:-$default_dagger}  # 0: no DAgger round (the MCM of stage 5 is used)
DAGGER_SEED=${DEMO_DAGGER_SEED:-$((200020 + CORRECTION_EPISODES))}  # past the online episodes' seeds (200000, ...)
# How the DAgger round's MCM learns from every record: finetune (one epoch from stage 5's MCM) or
# retrain (stage 5's recipe from scratch, tower pretraining included, on all of them). On Stack_D0
# the fine-tune changed nothing in closed loop (80% against 82%, session 33) and the retrain did
# what is said above; so a round turned on there retrains.
DAGGER_TRAINING=${DEMO_DAGGER_TRAINING:-$default_dagger_training}
case "$DAGGER_TRAINING" in
  finetune) dagger_tag="" dagger_how="the MCM fine-tuned one epoch on every record (about 4 min on 2 cores)" ;;
  retrain) dagger_tag="_retrain" dagger_how="the MCM trained again from scratch on every record (stage 5's time again, a little more)" ;;
  *) echo "DEMO_DAGGER_TRAINING must be finetune or retrain, not '$DAGGER_TRAINING'" >&2; exit 2 ;;
esac
# The demos' perturbation (DART-style noise, bursts, one-tick probes). Coffee's pod insertion
# does not survive the default's noise: its perturbed expert kept 2 of 9 demos at 0.2/0.05 and
# 4 of 4 at 0.1/0.02 (docs/benchmarks.md, session 17).
case "$TASK" in
  Coffee_*) default_noise=0.1 default_perturb=0.02 ;;
  *) default_noise=0.2 default_perturb=0.05 ;;
esac
NOISE=${DEMO_NOISE:-$default_noise}
PERTURB=${DEMO_PERTURB:-$default_perturb}
PROBE=${DEMO_PROBE:-0.3}
MCM_VIEW=robot0_eye_in_hand  # the MCM looks through the wrist (held-out F1 82.6% against 63.9% through agentview)
# The instructions that ran at the MCM's last K ticks go into its question (`corrections export
# --history`): how long the arm has held or moved (docs/benchmarks.md session 23). 0: the paper's question.
MCM_HISTORY=${DEMO_MCM_HISTORY:-$default_history}
# 1: the MCM flags a failure at the P(Yes) of best F0.5 on the correction data's held-out episodes
# (`phoenix eval mcm --calibrate`, written into the checkpoint, so its server uses it too), not at
# 0.5; failures are rare, so P(Yes) seldom reaches 0.5.
MCM_CALIBRATE=${DEMO_MCM_CALIBRATE:-$default_calibrate}
# The MPM's camera. robot0_eye_in_hand: the demos keep the wrist frames too and the MPM learns from
# them (Coffee_D0, 60 demos: the MPM alone 80% through the wrist against 24% through agentview,
# docs/benchmarks.md session 21); every product from the demos on is cached apart.
MPM_CAMERA=${DEMO_MPM_CAMERA:-$default_camera}
demo_cameras=agentview
view_tag=""
if [[ "$MPM_CAMERA" != agentview ]]; then
  demo_cameras="agentview,$MPM_CAMERA"
  view_tag="_mpm_$MPM_CAMERA"
fi
# The failure rule: the disagreement kinds whose correction changes closed-loop success on this
# task with an MPM through this camera, from their ceiling rows (services/simulator/correction.py
# FROZEN_RULES; gripper for Stack_D0 through agentview).
RULE=${DEMO_RULE:-$(.venv/bin/python -c "from services.simulator.correction import frozen_rule; print(frozen_rule('$TASK', '$MPM_CAMERA'))")}
CACHE=${DEMO_CACHE:-cache/demo}
RUNS=${DEMO_RUNS:-runs/demo/$TASK}  # per task, as the caches are named per task
mkdir -p "$CACHE" "$RUNS"

data="$CACHE/${TASK}_${DEMOS}_perturbed_probes${view_tag}.hdf5"
policy="$CACHE/policy_cpu_${TASK}_${DEMOS}demos_${POLICY_STEPS}steps${view_tag}"
mpm_data="$CACHE/mpm_data_${TASK}_${DEMOS}demos_every_step${view_tag}"
mpm="$CACHE/mpm_cpu_${TASK}_${DEMOS}demos_every_step${view_tag}"
sources="${CORRECTION_EPISODES}online"
if (( EXPERT_DEMOS > 0 )); then sources+="_${EXPERT_DEMOS}expert"; fi
corrections="$CACHE/corrections_${TASK}_${DEMOS}demos_${sources}_${RULE//,/+}_wrist${view_tag}"
history_tag=""
(( MCM_HISTORY > 0 )) && history_tag="_history$MCM_HISTORY"
export_dir="$corrections/export$history_tag"
mcm="$CACHE/mcm_cpu_${TASK}_${DEMOS}demos_${sources}_${RULE//,/+}_wrist${view_tag}${history_tag}"
dagger_mcm="$CACHE/mcm_cpu_${TASK}_${DEMOS}demos_${sources}_${DAGGER_EPISODES}phoenix_${RULE//,/+}_wrist${view_tag}${history_tag}${dagger_tag}"


step() { printf '\n== %s\n' "$*"; }

if [[ ! -f "$data.done" ]]; then
  step "1/8 collecting $DEMOS perturbed expert demos of $TASK with probes (on 2 cores Stack_D0 took 8-13 min for 60, 31 for 200; StackThree_D0 85 for 200; an interrupted run goes on where it stopped)"
  resume=(--overwrite)
  [[ -f "$data" ]] && resume=(--resume)
  $PHOENIX demos collect --task "$TASK" --n "$DEMOS" --workers 2 --cameras "$demo_cameras" \
    --noise "$NOISE" --perturb "$PERTURB" --probe "$PROBE" --out "$data" "${resume[@]}"
  touch "$data.done"
else
  step "1/8 demos: cached in $data"
fi
$PHOENIX demos inspect "$data" --contact-sheet "$RUNS/${TASK}_demo0.png"

# The MPM trains on one core (its fastest setting here). Meanwhile the other core does what needs
# only the demos: the policy's training, then the relabelling of the expert source's demos
# (stage 4), with its log in a file.
train_policy() {
  local resume=()
  [[ -f "$policy/config.json" ]] && resume=(--resume)
  $PHOENIX train policy --data "$data" --out "$policy" --preset cpu --steps "$POLICY_STEPS" "${resume[@]}" "$@"
  touch "$policy/.done"
}
relabel_expert_demos() {
  if (( EXPERT_DEMOS > 0 )); then
    $PHOENIX demos relabel "$data" --first "$EXPERT_DEMOS"  # resumable: finished demos are skipped
  fi
}
side_job=""
side_log="$RUNS/second_core.log"
if [[ -f "$policy/.done" ]]; then
  step "2/8 policy: cached in $policy"
elif [[ ! -f "$mpm/.done" ]]; then
  step "2/8 training the cpu policy, $POLICY_STEPS steps, on one core beside the MPM's training (about 30-50 min; progress in $side_log)"
else
  step "2/8 training the cpu policy, $POLICY_STEPS steps (about 40 min on 2 cores; Ctrl-C keeps a resumable checkpoint)"
  train_policy
fi
if [[ ! -f "$mpm/.done" ]]; then
  (
    if [[ ! -f "$policy/.done" ]]; then train_policy --threads 1; fi
    relabel_expert_demos
  ) > "$side_log" 2>&1 &
  side_job=$!
  # Ctrl-C reaches it too; on any other exit it is stopped the same way (resumable checkpoints).
  trap 'pkill -TERM -P "$side_job" 2>/dev/null; wait "$side_job" 2>/dev/null || true' EXIT
fi

if [[ ! -f "$mpm/.done" ]]; then
  step "3/8 building and training the cpu MPM (on one core: 32 min on 60 demos, 55 on 200; tower pretraining, then the LLaVA)"
  # Every step a training frame (held-out stays the 5 Hz ticks): 4x the frames, measured worth it.
  $PHOENIX data mpm --demos "$data" --out "$mpm_data" --train-stride 1 --camera "$MPM_CAMERA" --overwrite
  resume=(--overwrite)
  [[ -d "$mpm/checkpoints" || -d "$mpm/tower_pretraining" ]] && resume=(--resume)
  $PHOENIX train mpm --data "$mpm_data" --out "$mpm" --preset cpu "${resume[@]}"
  touch "$mpm/.done"
else
  step "3/8 MPM: cached in $mpm"
fi

if [[ -n "$side_job" ]]; then
  step "2/8 waiting for the second core's work to finish: the policy's training, the expert demos' relabelling ($side_log)"
  if ! wait "$side_job"; then
    tail -n 20 "$side_log"
    echo "the second core's work failed; its log: $side_log" >&2
    exit 1
  fi
  trap - EXIT
  grep -E "^trained to step|demos relabelled" "$side_log" || true
fi
if [[ "${DEMO_UNTIL:-}" == models ]]; then
  # A new task's failure rule comes from its ceiling rows (benchmarks/correction_ceiling.py),
  # which need the policy and the MPM first: stop here, measure, then run again with DEMO_RULE.
  step "stopping after the policy and the MPM (DEMO_UNTIL=models): $policy, $mpm/model"
  exit 0
fi

expert_step=""
(( EXPERT_DEMOS > 0 )) && expert_step=", then the ticks of $EXPERT_DEMOS demos as \"no failure\" (the expert source)"
if [[ ! -f "$corrections/.done" ]]; then
  step "4/8 correction data: $CORRECTION_EPISODES online MPM + policy rollouts, the scripted corrector fixing the MPM's mistakes under the task's failure rule ($RULE), wrist frames kept for the MCM (about $((CORRECTION_EPISODES / 4)) min on 2 cores)$expert_step"
  # No --balance: it would cap the mistake that costs episodes (closing too early) at a few
  # dozen records (docs/benchmarks.md).
  $PHOENIX corrections collect --source online --task "$TASK" --policy "$policy" --mpm "$mpm/model" \
    --episodes "$CORRECTION_EPISODES" --workers 2 --view "$MCM_VIEW" --correct-kinds "$RULE" --out "$corrections"
  if (( EXPERT_DEMOS > 0 )); then
    # The expert source teaches what normal states look like: held-out precision 83.6% -> 90.7%,
    # F1 82.9% -> 85.9% on Stack_D0 (docs/benchmarks.md "The expert source"). Its labels are the
    # oracle's look-ahead, as the other sources' are: relabelled beside stage 3 (12-40 s a demo),
    # so this finds them done unless the MPM was cached.
    relabel_expert_demos
    $PHOENIX corrections collect --source expert --task "$TASK" --demos "$data" --episodes "$EXPERT_DEMOS" \
      --view "$MCM_VIEW" --out "$corrections"
  fi
  touch "$corrections/.done"
else
  step "4/8 correction data: cached in $corrections"
fi
# An export from before the split by each episode's own draw is redone: stage 6's export must hold
# out the same episodes as this one, on which its MCM is calibrated.
if ! grep -q '"split": "episode_draw"' "$export_dir/meta.json" 2>/dev/null; then
  $PHOENIX corrections export "$corrections" --out "$export_dir" --camera "$MCM_VIEW" --history "$MCM_HISTORY"
fi
$PHOENIX corrections inspect "$corrections" --contact-sheet "$RUNS/${TASK}_failures.png" || true

# train_mcm DATA OUT [OPTION ...]: the recipe's MCM training (stages 5 and 6), resumed if OUT holds a
# checkpoint or a tower pretraining state.
# --turn2 all: turn 2 learns the oracle's answer at every tick, not only at the failures
# (held-out F1 88.6% against 80.2%; docs/benchmarks.md).
# --threads 0: both cores on an idle machine, one if another job is busy (two threads beside a
# busy core ran at half the speed of one: benchmarks/thread_contention.py).
train_mcm() {
  local data=$1 out=$2 resume=(--overwrite)
  shift 2
  [[ -d "$out/checkpoints" || -d "$out/tower_pretraining" ]] && resume=(--resume)
  $PHOENIX train mcm --data "$data" --out "$out" --preset cpu --turn2 all --threads 0 "$@" "${resume[@]}"
}

# calibrate_mcm MCM LOG: with MCM_CALIBRATE, the threshold is chosen once on the held-out episodes
# of stage 5's export (held out of every MCM here) and kept in the checkpoint, so its server and the
# DAgger round's rollouts use it too. A cached MCM calibrated before is not evaluated again, unless
# it was calibrated by F1, before session 31: its record has no "fbeta".
calibrate_mcm() {
  local model=$1/model log=$2
  (( MCM_CALIBRATE )) || return 0
  grep -q '"fbeta"' "$model/phoenix_mllm.json" && return 0
  step "calibrating the MCM's failure threshold on the held-out correction episodes (a few min): $model"
  if ! $PHOENIX eval mcm --checkpoint "$model" --data "$export_dir" --calibrate | tee "$log"; then
    echo "warning: no threshold calibrated (see above); the MCM flags failures at P(Yes) >= 0.5" >&2
  fi
}

if [[ ! -f "$mcm/.done" ]]; then
  step "5/8 training the cpu MCM on the correction data, turn 2 on every tick (10-30 min on 2 cores)"
  train_mcm "$export_dir" "$mcm"
  $PHOENIX eval mcm --checkpoint "$mcm/model" --data "$export_dir" | tee "$RUNS/mcm_eval.txt"
  touch "$mcm/.done"
else
  step "5/8 MCM: cached in $mcm"
fi
calibrate_mcm "$mcm" "$RUNS/mcm_calibration.txt"

final_mcm="$mcm"
if (( DAGGER_EPISODES > 0 )); then
  final_mcm="$dagger_mcm"
  if [[ ! -f "$dagger_mcm/.done" ]]; then
    step "6/8 a DAgger round: $DAGGER_EPISODES Phoenix rollouts (the MCM decides, the scripted corrector only labels; about $((DAGGER_EPISODES / 3)) min on 2 cores), then $dagger_how"
    # The online records never hold the states the MCM's own misses lead to; these do (closed-loop
    # recall 0.79 -> 0.89 on Stack_D0, docs/benchmarks.md "A DAgger round for the MCM"). On session
    # 34's build as many more online episodes did as well (docs/benchmarks.md session 35).
    $PHOENIX corrections collect --source phoenix --task "$TASK" --policy "$policy" --mpm "$mpm/model" --mcm "$mcm/model" \
      --episodes "$DAGGER_EPISODES" --seed "$DAGGER_SEED" --workers 2 --view "$MCM_VIEW" --correct-kinds "$RULE" \
      --out "$corrections"
    $PHOENIX corrections export "$corrections" --out "${export_dir}_dagger" --camera "$MCM_VIEW" --history "$MCM_HISTORY"
    if [[ "$DAGGER_TRAINING" == retrain ]]; then
      train_mcm "${export_dir}_dagger" "$dagger_mcm"
    else
      train_mcm "${export_dir}_dagger" "$dagger_mcm" --init-from "$mcm/model" --epochs 1 --tower-pretrain-epochs 0 --lr 1e-3
    fi
    $PHOENIX eval mcm --checkpoint "$dagger_mcm/model" --data "$export_dir" | tee "$RUNS/mcm_dagger_eval.txt"
    touch "$dagger_mcm/.done"
  else
    step "6/8 MCM after the DAgger round: cached in $dagger_mcm"
  fi
  calibrate_mcm "$dagger_mcm" "$RUNS/mcm_dagger_calibration.txt"
fi

# Stage 7 runs through the servers, as a deployment does: `phoenix up` starts the simulator, policy,
# MPM and MCM servers as local processes and `phoenix eval table` drives them over HTTP (the same
# per-seed outcomes as in-process `phoenix eval policy`: docs/benchmarks.md).
table="$RUNS/table"
up_log="$RUNS/phoenix_up.log"
step "7/8 phoenix up (simulator, policy, MPM, MCM servers), then $TRIALS episodes each with MPM-alone (motion), Phoenix (MPM + MCM) and oracle instructions through them, same seeds (about $(( (TRIALS * 3 * 18 + 59) / 60 + 1 )) min)"
$PHOENIX up --services simulator,policy,mpm,mcm --privileged --policy-checkpoint "$policy" --mpm-checkpoint "$mpm/model" \
  --mcm-checkpoint "$final_mcm/model" --log-dir "$RUNS/server_logs" > "$up_log" 2>&1 &
up_pid=$!
stop_servers() { kill -TERM "$up_pid" 2>/dev/null && wait "$up_pid" 2>/dev/null || true; }
trap stop_servers EXIT
until grep -q "all healthy" "$up_log"; do
  if ! kill -0 "$up_pid" 2>/dev/null; then
    cat "$up_log"
    echo "phoenix up failed; the servers' logs are in $RUNS/server_logs/" >&2
    exit 1
  fi
  sleep 2
done
cat "$up_log"
# A table run resumes from its log: a finished one only prints its table again, so start afresh.
rm -rf "$table"
$PHOENIX eval table --tasks "$TASK" --methods motion,phoenix,oracle --trials "$TRIALS" --workers 2 --render needed \
  --out "$table" ${MAX_STEPS:+--max-steps "$MAX_STEPS"}
stop_servers
trap - EXIT

step "8/8 summary ($TASK, $TRIALS trials, same seeds, through the servers: the table above, in $table/table.md)"
echo "per-tick correction log: $table/log.sqlite (phoenix log show $table); frames: $table/frames/; plot: $table/table.png"
echo "servers' logs: $RUNS/server_logs/"
