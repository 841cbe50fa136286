#!/usr/bin/env bash
# The Ant study's branches (docs/results.md, "When does Collaborative Adaptation help on the Ant?"), one runner
# at a time: MQF and CA-MQF on the two failures the severity map chose, then the second graph on the first.
# Every seed branches from its own team's malfunction.pt (runs/ant__mqf__<seed>/ in the workdir), made by
#   python tools/runner.py --protocol ant --methods mqf --seeds <seeds> ... (the protocol's pre-training).
# Usage, from the repository root:  results/ant_study/run_study.sh /work/snap24 /work/ant36 4 5 6
# (a snapshot of the scripts, the workdir, the seeds; rerun it to resume; SIGTERM to its runner stops the chain).
set -u
snapshot=$1 workdir=$2
shift 2
budget=(--total-episodes 12000 --eval-every 200 --eval-episodes 20 --test-episodes 500 --checkpoint-every 500)
lock_first=(--branch-from "runs/ant__mqf__{seed}/malfunction.pt" --malfunction-mode lock --malfunction-agent agent_0)
# The second graph for agent_0 and agent_3 failed: each failed leg cares only about the two healthy legs, half each
graph2="all|self,agent_0>agent_0:0,agent_0>agent_1:0.5,agent_0>agent_2:0.5,agent_3>agent_3:0,agent_3>agent_1:0.5,agent_3>agent_2:0.5"
runner=(python tools/runner.py --script iqf_mqf_ca.py --scripts-dir "$snapshot" --workdir "$workdir" --workers 2 --seeds "$@")

"${runner[@]}" --grid algo=mqf,ca-mqf --name-prefix study-lock-agent_0+agent_3 -- \
    "${lock_first[@]}" --later-malfunctions agent_3@8001 "${budget[@]}"
rc=$?; [ $rc -eq 130 ] && exit $rc
"${runner[@]}" --grid algo=mqf,ca-mqf --name-prefix study-lock-agent_0+agent_1 -- \
    "${lock_first[@]}" --later-malfunctions agent_1@8001 "${budget[@]}"
rc=$?; [ $rc -eq 130 ] && exit $rc
"${runner[@]}" --name-prefix study-lock-agent_0+agent_3-g2 -- --algo ca-mqf --relational-graph "$graph2" \
    "${lock_first[@]}" --later-malfunctions agent_3@8001 "${budget[@]}"
