#!/usr/bin/env bash
# Reproduce the study: every task × strategy × seed with the study's settings, then report.py's tables and figures.
#
#   bash run_all.sh                                   the full grid: 9 tasks × 5 strategies × seeds 1-5 (225 runs)
#   bash run_all.sh --envs Hopper-v5,Walker2d-v5,HalfCheetah-v5   the MuJoCo tasks that extend the study (75 runs)
#   bash run_all.sh --envs CartPole-v1,Acrobot-v1 --schedules constant,zshape --seeds 1,2
#   bash run_all.sh --timesteps-scale 0.01 --jobs 2   a quick look: every budget scaled by 0.01
#   bash run_all.sh --launcher slurm --partition cpu --time 12:00:00 --wait
#   bash run_all.sh --dry-run                         print the python ppo_clip.py commands, run nothing
#
# A finished run is skipped and an interrupted one resumed (--resume), so rerunning after a crash, a lost node or
# Ctrl-C completes the grid without redoing work. Runs go to OUT/ENV__SCHEDULE__SEED, their logs to OUT/logs/.
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"

known_lists() { # STUDY_ENVS (the study's tasks), ALL_ENVS (and those that extend it: MuJoCo) and ALL_SCHEDULES
    local lists  # from envs.py and schedules.py, the one place that lists each
    lists="$(cd "$HERE" && "$PYTHON_BIN" -c 'import envs, schedules; print(",".join(envs.study_tasks())); print(",".join(envs.study_tasks(extensions=True))); print(",".join(schedules.SCHEDULES))')" \
        || die "could not read the study's tasks from envs.py with $PYTHON_BIN"
    { read -r STUDY_ENVS; read -r ALL_ENVS; read -r ALL_SCHEDULES; } <<< "$lists"
}

usage() {
    cat <<EOF
usage: bash run_all.sh [options]

  --envs LIST            comma list of tasks (default: the study's nine; the MuJoCo tasks, which extend the study,
                         run only when named); allowed: ${ALL_ENVS//,/, }
  --schedules LIST       comma list of strategies (default: all five): ${ALL_SCHEDULES//,/, }
  --seeds LIST           comma list of seeds, non-negative integers (default: 1,2,3,4,5)
  --jobs N               runs in parallel; with slurm, the array's throttle (default: number of cores, $(nproc))
  --launcher local|slurm run here, or submit one Slurm job array (one run per task, 1 CPU each) (default: local)
  --timesteps-scale F    multiply every task's budget by F > 0 (default: 1)
  --out DIR              where the runs go (default: runs/paper; with --timesteps-scale F: runs/paper-scaleF)
  --dry-run              print one 'python ppo_clip.py ...' command per run to be made, and run nothing
  --no-truncation-bootstrap
                         run as the study's Stable-Baselines3 (< 1.4.0) did: a time limit ends an episode like a
                         termination (no bootstrap from V(final observation)); the runs go to
                         OUT/ENV__SCHEDULE__SEED__no-truncation-bootstrap
  --compile              pass --compile to every run: torch.compile the loss, ~15-25% faster updates for the MLP
                         tasks after 20-60 s of compilation per run (worth it for the 1e6 and 2e6 step budgets)
  --python PATH          the Python to run with (default: \$PYTHON, or python3 from PATH)
 slurm only:
  --partition P, --time T, --account A
                         passed to sbatch as --partition, --time, --account
  --sbatch-args "ARGS"   further sbatch flags, e.g. "--qos=low --mem-per-cpu=4G"
  --wait                 wait for the array to finish, then make the report here; without it, the report is a
                         Slurm job that starts once every task of the array has ended
EOF
}

die() {
    echo "run_all.sh: error: $*" >&2
    exit 2
}

contains() { # contains ITEM COMMA_LIST
    [[ ",$2," == *",$1,"* ]]
}

absolute() { # a path made absolute without resolving symlinks (a venv's python is a symlink that must stay one)
    if [[ "$1" == /* ]]; then echo "$1"; else echo "$PWD/${1#./}"; fi
}

unset ENVS SCHEDULES  # unset: all of them (set but empty is an error)
SEEDS="1,2,3,4,5"
JOBS="$(nproc)"
LAUNCHER="local"
SCALE="1"
OUT=""
DRY_RUN=0
COMPILE=0
NO_BOOTSTRAP=0
WAIT=0
PYTHON_BIN="${PYTHON:-python3}"
SBATCH_OPTIONS=()
HELP=0

while (($#)); do
    option="$1"
    case "$option" in
        -h | --help) HELP=1; shift; continue ;;
        --dry-run) DRY_RUN=1; shift; continue ;;
        --compile) COMPILE=1; shift; continue ;;
        --no-truncation-bootstrap) NO_BOOTSTRAP=1; shift; continue ;;
        --wait) WAIT=1; shift; continue ;;
        --envs | --schedules | --seeds | --jobs | --launcher | --timesteps-scale | --out | --python | --partition | \
            --time | --account | --sbatch-args)
            (($# >= 2)) || die "$option needs a value"
            value="$2"
            shift 2 ;;
        *) die "unknown option '$option' (see --help)" ;;
    esac
    case "$option" in
        --envs) ENVS="$value" ;;
        --schedules) SCHEDULES="$value" ;;
        --seeds) SEEDS="$value" ;;
        --jobs) JOBS="$value" ;;
        --launcher) LAUNCHER="$value" ;;
        --timesteps-scale) SCALE="$value" ;;
        --out) OUT="$value" ;;
        --python) PYTHON_BIN="$value" ;;
        --partition | --time | --account) SBATCH_OPTIONS+=("$option=$value") ;;
        --sbatch-args) read -r -a extra <<< "$value"; SBATCH_OPTIONS+=("${extra[@]}") ;;
    esac
done

# ---- validate everything before anything starts ----------------------------------------------------------------
command -v "$PYTHON_BIN" > /dev/null || die "--python: '$PYTHON_BIN' not found"
known_lists
if ((HELP)); then
    usage
    exit 0
fi
ENVS="${ENVS-$STUDY_ENVS}"
SCHEDULES="${SCHEDULES-$ALL_SCHEDULES}"
IFS=, read -r -a env_list <<< "$ENVS"
IFS=, read -r -a schedule_list <<< "$SCHEDULES"
IFS=, read -r -a seed_list <<< "$SEEDS"
((${#env_list[@]})) || die "--envs is empty; allowed: ${ALL_ENVS//,/, }"
((${#schedule_list[@]})) || die "--schedules is empty; allowed: ${ALL_SCHEDULES//,/, }"
((${#seed_list[@]})) || die "--seeds is empty; give non-negative integers such as 1,2,3"
no_repeats() { # no_repeats FLAG ITEM... : two runs of one directory at once would clobber each other
    local seen=","
    local flag="$1"
    shift
    for item in "$@"; do
        [[ "$seen" != *",$item,"* ]] || die "$flag: '$item' is given twice"
        seen+="$item,"
    done
}
for env_id in "${env_list[@]}"; do
    contains "$env_id" "$ALL_ENVS" || die "--envs: unknown task '$env_id'; allowed: ${ALL_ENVS//,/, }"
done
for schedule in "${schedule_list[@]}"; do
    contains "$schedule" "$ALL_SCHEDULES" || die "--schedules: unknown strategy '$schedule'; allowed: ${ALL_SCHEDULES//,/, }"
done
for seed in "${seed_list[@]}"; do
    [[ "$seed" =~ ^[0-9]+$ ]] || die "--seeds: '$seed' is not a non-negative integer"
done
no_repeats --envs "${env_list[@]}"
no_repeats --schedules "${schedule_list[@]}"
no_repeats --seeds "${seed_list[@]}"
[[ "$JOBS" =~ ^[1-9][0-9]*$ ]] || die "--jobs: '$JOBS' is not a positive integer"
[[ "$LAUNCHER" == local || "$LAUNCHER" == slurm ]] || die "--launcher: '$LAUNCHER'; allowed: local, slurm"
[[ "$SCALE" =~ ^([0-9]+\.?[0-9]*|\.[0-9]+)([eE][-+]?[0-9]+)?$ ]] && awk "BEGIN { exit !($SCALE > 0) }" \
    || die "--timesteps-scale: '$SCALE' is not a number > 0"
if [[ "$LAUNCHER" == local ]] && ((${#SBATCH_OPTIONS[@]} || WAIT)); then
    die "--partition, --time, --account, --sbatch-args and --wait need --launcher slurm"
fi
if [[ "$PYTHON_BIN" == */* ]]; then PYTHON_BIN="$(absolute "$PYTHON_BIN")"; else PYTHON_BIN="$(command -v "$PYTHON_BIN")"; fi
if [[ "$LAUNCHER" == slurm && "$DRY_RUN" == 0 ]]; then
    command -v sbatch > /dev/null || die "--launcher slurm: sbatch is not on PATH"
fi
if [[ -z "$OUT" ]]; then  # a quick look at a smaller scale must not pass for the study's runs
    OUT="runs/paper"
    [[ "$SCALE" == 1 ]] || OUT="runs/paper-scale$SCALE"
fi
OUT="$(absolute "$OUT")"

# ---- the grid: one command per run that is not finished yet ----------------------------------------------------
# Budgets come from envs.py (the one place that holds the study's settings); statuses from runs.run_status.
mapfile -t budgets < <(cd "$HERE" && "$PYTHON_BIN" -c '
import sys, envs
for env_id in sys.argv[2].split(","):
    print(max(1, round(envs.STUDY_SETTINGS[env_id]["total_timesteps"] * float(sys.argv[1]))))
' "$SCALE" "$ENVS")
((${#budgets[@]} == ${#env_list[@]})) || die "could not read the study's budgets from envs.py with $PYTHON_BIN"

run_dirs=()
run_budgets=()
base_commands=()
for i in "${!env_list[@]}"; do
    for schedule in "${schedule_list[@]}"; do
        for seed in "${seed_list[@]}"; do
            run_dir="$OUT/${env_list[$i]}__${schedule}__${seed}"
            if ((NO_BOOTSTRAP)); then
                run_dir+="__no-truncation-bootstrap"
            fi
            command="$(printf '%q ' "$PYTHON_BIN" "$HERE/ppo_clip.py" --env-id "${env_list[$i]}" \
                --clip-schedule "$schedule" --seed "$seed" --run-dir "$run_dir")"
            if [[ "$SCALE" != 1 ]]; then
                command+="--total-timesteps ${budgets[$i]} "
            fi
            if ((COMPILE)); then
                command+="--compile "
            fi
            if ((NO_BOOTSTRAP)); then
                command+="--no-truncation-bootstrap "
            fi
            run_dirs+=("$run_dir")
            run_budgets+=("${budgets[$i]}")
            base_commands+=("${command% }")
        done
    done
done

# Each run's status ('unevaluated': training finished, evaluation did not), and the budget it was started with.
mapfile -t statuses < <(cd "$HERE" && "$PYTHON_BIN" -c '
import json, sys
from pathlib import Path
from runs import run_status
for run_dir in map(Path, sys.argv[1:]):
    config = run_dir / "config.json"
    try:
        budget = json.loads(config.read_text()).get("total_timesteps", "-") if config.exists() else "-"
    except ValueError:
        budget = "-"
    status = run_status(run_dir)
    if status == "finished" and not (run_dir / "eval.json").exists():
        status = "unevaluated"
    print(status, budget)
' "${run_dirs[@]}")
((${#statuses[@]} == ${#run_dirs[@]})) || die "could not read the run directories' status with $PYTHON_BIN"

problems=()
for i in "${!run_dirs[@]}"; do
    read -r status budget <<< "${statuses[$i]}"
    statuses[$i]="$status"
    expected="${run_budgets[$i]}"
    if [[ "$status" == started && -f "${run_dirs[$i]}/checkpoint.pt" ]]; then
        problems+=("${run_dirs[$i]}: its checkpoint is unreadable; move the directory away to start the run over")
    elif [[ "$status" != absent && "$budget" != - && "$budget" != "$expected" ]]; then
        problems+=("${run_dirs[$i]}: holds a run of $budget timesteps, this grid asks for $expected; use another --out")
    fi
done
if ((${#problems[@]})); then
    printf 'run_all.sh: error: %s\n' "${problems[@]}" >&2
    exit 2
fi

# How a run is started depends on what its directory holds when it starts (a Slurm task may start much later).
decide='if [[ -f "$2/checkpoint.pt" ]]; then set -- "$1 --resume"; elif [[ -f "$2/config.json" ]]; then set -- "$1 --overwrite"; else set -- "$1"; fi'

pending=()
skipped=0
for i in "${!run_dirs[@]}"; do
    if [[ "${statuses[$i]}" == finished ]]; then
        skipped=$((skipped + 1))
        continue
    fi
    pending+=("$i")
done

if ((DRY_RUN)); then
    for i in "${pending[@]}"; do
        set -- "${base_commands[$i]}" "${run_dirs[$i]}"
        eval "$decide"
        echo "$1"
    done
    echo "run_all.sh: ${#pending[@]} runs to make, $skipped finished runs skipped (dry run: nothing started)" >&2
    exit 0
fi
echo "run_all.sh: ${#pending[@]} runs to make, $skipped finished runs skipped; out: $OUT" >&2

# The task list, and the script that makes run number N of it: one directory per invocation, so that the tasks
# of an array still queued from an earlier invocation keep reading their own list.
mkdir -p "$OUT/.grid" "$OUT/logs"  # the first thing written
grid="$(mktemp -d "$OUT/.grid/$(date -u +%Y%m%dT%H%M%S).XXXX")"
: > "$grid/commands.txt"
: > "$grid/run_dirs.txt"
for i in "${pending[@]}"; do
    echo "${base_commands[$i]}" >> "$grid/commands.txt"
    echo "${run_dirs[$i]}" >> "$grid/run_dirs.txt"
done
cat > "$grid/task.sh" <<EOF
#!/usr/bin/env bash
# Make run number \$1 (0-based) of commands.txt: resume it if it has a checkpoint, start it over if it stopped
# before its first checkpoint, start it otherwise. Output: OUT/logs/RUN.log.
set -uo pipefail
line=\$((\$1 + 1))
command="\$(sed -n "\${line}p" "$grid/commands.txt")"
run_dir="\$(sed -n "\${line}p" "$grid/run_dirs.txt")"
set -- "\$command" "\$run_dir"
$decide
exec >> "$OUT/logs/\$(basename "\$run_dir").log" 2>&1
echo "\$(date -u +%FT%TZ) \$1"
# Python replaces this shell, so that SIGTERM (Slurm's time limit, scancel) reaches it and it saves a checkpoint.
eval "exec \$1"
EOF

report() {
    "$PYTHON_BIN" "$HERE/report.py" "$OUT"
}

if ((${#pending[@]} == 0)); then
    report
    exit 0
fi

if [[ "$LAUNCHER" == local ]]; then
    failed=0
    seq 0 $((${#pending[@]} - 1)) | xargs -P "$JOBS" -n 1 bash "$grid/task.sh" || failed=1
    if ((failed)); then
        echo "run_all.sh: some runs failed; see $OUT/logs/. Rerun the same command to retry them." >&2
    fi
    report
    exit "$failed"
fi

# ---- Slurm: one array task per run, 1 CPU each, at most JOBS at a time -------------------------------------------
wait_flag=()
if ((WAIT)); then
    wait_flag=(--wait)
fi
# --signal: SIGTERM 5 minutes before the time limit, to the batch shell, which task.sh has made the run itself.
array_job="$(sbatch --parsable --job-name=ppo-clip-grid --array="0-$((${#pending[@]} - 1))%$JOBS" \
    --cpus-per-task=1 --ntasks=1 --signal=B:TERM@300 --output="$OUT/logs/slurm-%A_%a.out" \
    "${SBATCH_OPTIONS[@]}" "${wait_flag[@]}" --wrap="exec bash $(printf %q "$grid/task.sh") \$SLURM_ARRAY_TASK_ID")" || {
    echo "run_all.sh: the array ended with failed tasks (or sbatch failed); see $OUT/logs/" >&2
    report || true
    exit 1
}
array_job="${array_job%%;*}"
if ((WAIT)); then
    echo "run_all.sh: Slurm array $array_job finished" >&2
    report
    exit 0
fi
report_job="$(sbatch --parsable --job-name=ppo-clip-report --dependency="afterany:$array_job" --ntasks=1 \
    --cpus-per-task=1 --output="$OUT/logs/slurm-report-%j.out" "${SBATCH_OPTIONS[@]}" \
    --wrap="$(printf '%q ' "$PYTHON_BIN" "$HERE/report.py" "$OUT")")"
echo "run_all.sh: submitted Slurm array $array_job (${#pending[@]} runs) and report job ${report_job%%;*}," \
    "which starts when every task has ended; the report goes to $OUT/report" >&2
