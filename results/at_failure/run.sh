#!/usr/bin/env bash
# What the team keeps at the failure (docs: results/at_failure/README.md), one runner at a time, rerun to resume:
#   1. the grid-world cell: Table I's VDN and CA-VDN, seeds 1-10, with --at-failure empty-memory;
#   2. the Ant study with an empty memory: MQF and CA-MQF on the Ant study's two failures (agent_0 + agent_3
#      locked, agent_0 + agent_1 locked), seeds 4-8, 4000 episodes after the failure, branched from the committed
#      team files (results/ant_study/teams/: no memory, optimizer or target net, so --at-failure
#      empty-memory-and-optimizer, the target starting as the acting net).
# Usage, from the repository root:  results/at_failure/run.sh /work/snap49 /work/w49
# (a snapshot of the scripts, e.g. `git worktree add --detach /work/snap49 <commit>`, and the workdir).
set -u
snapshot=$1 workdir=$2
# Each team's branch point: its team file beside the eval log (and TensorBoard events) of the run it was cut from,
# unpacked from the light format results/ commits them in (tools/logs.py)
for seed in 4 5 6 7 8; do
    source=results/ant_study/team_logs/ant__mqf__$seed
    [ "$seed" -le 5 ] && source=results/ant_protocol/runs/ant__mqf__$seed
    folder=$workdir/runs/ant__mqf__$seed
    mkdir -p "$folder"
    cp -n results/ant_study/teams/ant__mqf__$seed.pt "$folder/team.pt"
    [ -e "$folder/eval.jsonl" ] || python tools/logs.py unpack "$source" --out "$folder"
done
python tools/runner.py --protocol gridworld --methods vdn ca-vdn --name-prefix empty-memory --workers 2 \
    --scripts-dir "$snapshot" --workdir "$workdir" -- --at-failure empty-memory
rc=$?; [ $rc -eq 130 ] && exit $rc
budget=(--total-episodes 12000 --eval-every 200 --eval-episodes 20 --test-episodes 500 --checkpoint-every 500)
team=(--branch-from "runs/ant__mqf__{seed}/team.pt" --at-failure empty-memory-and-optimizer)
lock_first=("${team[@]}" --malfunction-mode lock --malfunction-agent agent_0)
runner=(python tools/runner.py --script iqf_mqf_ca.py --scripts-dir "$snapshot" --workdir "$workdir" --workers 2)
for failure in agent_3 agent_1; do  # seed by seed, MQF beside CA-MQF, so that each pair is complete in turn
    for seed in 4 5 6 7 8; do
        "${runner[@]}" --seeds "$seed" --grid algo=mqf,ca-mqf --name-prefix "empty-lock-agent_0+$failure" -- \
            "${lock_first[@]}" --later-malfunctions "$failure@8001" "${budget[@]}"
        rc=$?; [ $rc -eq 130 ] && exit $rc
    done
done
