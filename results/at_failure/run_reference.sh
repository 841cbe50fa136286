#!/usr/bin/env bash
# The crippled-from-scratch reference (results/at_failure/README.md): a fresh MQF team trained with the Ant study's
# failures present from its second episode on, 8000 episodes with them, seeds 4-6 of each failure. The legs fail
# after episodes 1 and 2, within the first 10000 steps of uniformly random actions, and --at-failure empty-memory
# drops those random healthy steps, so the team learns only from crippled transitions. A locked leg is held where
# the random play of episode 1 (or 2) left it, not where a trained gait would: see the README.
# Usage, from the repository root, after run.sh:  results/at_failure/run_reference.sh /work/snap49 /work/w49
# The two failures run side by side, a runner and a core each, seed after seed: three rounds of two runs (one runner
# of two workers per failure would take four, its third seed alone). SIGINT/SIGTERM stop both; rerun to resume.
set -u
snapshot=$1 workdir=$2
budget=(--total-episodes 8002 --eval-every 200 --eval-episodes 20 --test-episodes 500 --checkpoint-every 500)
crippled=(--algo mqf --malfunction-mode lock --malfunction-agent agent_0 --malfunction-episode 1 --at-failure empty-memory)
runner=(python tools/runner.py --script iqf_mqf_ca.py --scripts-dir "$snapshot" --workdir "$workdir" --workers 1)
pids=()
trap 'kill -TERM "${pids[@]}" 2>/dev/null' INT TERM  # set before the runners start: a stop never misses them
for failure in agent_3 agent_1; do
    "${runner[@]}" --seeds 4 5 6 --name-prefix "crippled-lock-agent_0+$failure" -- \
        "${crippled[@]}" --later-malfunctions "$failure@2" "${budget[@]}" &
    pids+=($!)
done
status=0
for pid in "${pids[@]}"; do
    while true; do  # a trapped signal ends `wait` early: wait again until the runner has stopped
        wait "$pid"
        rc=$?
        kill -0 "$pid" 2>/dev/null || break
    done
    [ $rc -ne 0 ] && status=$rc
done
exit $status
