#!/usr/bin/env bash
# One validation step of the UTD-MHAD depth recipe (train subjects 1, 3, 5; validate on 7), pinned
# to one core: run_step.sh NAME [overrides...]. Logs to outputs/logs/NAME.log (with /usr/bin/time -v).
set -u
name=$1; shift
cd "$(dirname "$0")/../.."
mkdir -p outputs/logs
# UTD_ROOT: the UTD-MHAD folder (required); PYTHON: the interpreter with snnstudy installed.
: "${UTD_ROOT:?set UTD_ROOT to the UTD-MHAD folder (e.g. the training half)}"
export OMP_NUM_THREADS=1
taskset -c 1 /usr/bin/time -v "${PYTHON:-python}" -m snnstudy arm=depth data=utd_mhad \
  data.root="$UTD_ROOT" train.num_threads=1 tracking.experiment=utd_depth_dev \
  tracking.log_model=false tracking.run_name="$name" "$@" > "outputs/logs/$name.log" 2>&1
grep -o "epochs: [0-9]*/[0-9]* epoch, [0-9.]* s, loss=[0-9.]* val_acc=[0-9.]*" "outputs/logs/$name.log" | tail -n 40
grep -E "Elapsed|Maximum resident" "outputs/logs/$name.log"
