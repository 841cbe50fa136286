#!/usr/bin/env bash
# usage: run_configs.sh SCRIPTS_DIR OUT_DIR [config ...]   -- same-seed short runs for the byte-identity check
set -u
S=$1; O=$2; shift 2
G="--total-episodes 600 --malfunction-episode 300 --eval-every 25 --checkpoint-every 100 --log-every 300"
A="--total-episodes 200 --malfunction-episode 150 --max-episode-steps 100 --learning-starts 1000 --batch-size 64 --n-action-samples 64 --hidden-size 64 --buffer-size 30000 --eval-every 25 --eval-episodes 2 --test-episodes 3 --checkpoint-every 50 --log-every 100"
AM="--total-episodes 200 --malfunction-episode 150 --max-episode-steps 100 --learning-starts 1000 --batch-size 64 --hidden-size 64 --buffer-size 30000 --eval-every 25 --eval-episodes 2 --test-episodes 3 --checkpoint-every 50 --log-every 100"
run() { # name dir cmd...
  local name=$1; shift
  mkdir -p "$O/$name" && (cd "$O/$name" && "$@" > stdout.txt 2>&1; echo "rc $?" >> stdout.txt)
}
want() { [ -z "$CONFIGS" ] || [[ " $CONFIGS " == *" $1 "* ]]; }
CONFIGS="$*"
for s in idqn vdn_ca; do
  want $s-default && run $s-default python $S/$s.py $G --run-name r
  want $s-behaviour && run $s-behaviour python $S/$s.py $G --detection behaviour --run-name r
  want $s-return && run $s-return python $S/$s.py $G --detection return --return-threshold 5 --run-name r
  want $s-later && run $s-later python $S/$s.py $G --later-malfunctions blue@450 --run-name r
  if want $s-resume; then
    run $s-resume python $S/$s.py $(echo $G | sed 's/--total-episodes 600/--total-episodes 450/') --keep-checkpoint --run-name r
    (cd $O/$s-resume && python $S/$s.py --resume --run-name r --total-episodes 600 >> stdout.txt 2>&1; echo "rc $?" >> stdout.txt)
  fi
done
for algo in mqf iqf; do
  want qf-$algo-default && run qf-$algo-default python $S/iqf_mqf_ca.py --algo $algo $A --run-name r
done
want qf-ca-default && run qf-ca-default python $S/iqf_mqf_ca.py --algo ca-mqf $A --malfunction-mode lock --run-name r
want qf-behaviour && run qf-behaviour python $S/iqf_mqf_ca.py --algo ca-mqf $A --detection behaviour --malfunction-mode reversed --run-name r
want qf-return && run qf-return python $S/iqf_mqf_ca.py --algo ca-mqf $A --detection return --return-threshold 3 --run-name r
want qf-later && run qf-later python $S/iqf_mqf_ca.py --algo ca-mqf $A --later-malfunctions agent_3@175 --run-name r
if want qf-branch; then
  run qf-branch python $S/iqf_mqf_ca.py --algo mqf $A --malfunction-checkpoint --malfunction-mode lock --run-name m
  (cd $O/qf-branch && python $S/iqf_mqf_ca.py --algo ca-mqf $A --malfunction-mode lock --branch-from runs/m/malfunction.pt --run-name c >> stdout.txt 2>&1; echo "rc $?" >> stdout.txt)
  (cd $O/qf-branch && python $S/iqf_mqf_ca.py --algo ca-mqf $A --malfunction-mode weak --branch-from runs/m/malfunction.pt --run-name w >> stdout.txt 2>&1; echo "rc $?" >> stdout.txt)
fi
if want qf-resume; then
  run qf-resume python $S/iqf_mqf_ca.py --algo ca-mqf $(echo $A | sed 's/--total-episodes 200/--total-episodes 170/') --keep-checkpoint --malfunction-mode lock --run-name r
  (cd $O/qf-resume && python $S/iqf_mqf_ca.py --resume --run-name r --total-episodes 200 >> stdout.txt 2>&1; echo "rc $?" >> stdout.txt)
fi
want maddpg-default && run maddpg-default python $S/maddpg.py $AM --run-name r
want maddpg-behaviour && run maddpg-behaviour python $S/maddpg.py $AM --detection behaviour --malfunction-mode reversed --run-name r
want maddpg-return && run maddpg-return python $S/maddpg.py $AM --detection return --return-threshold 3 --run-name r
want maddpg-later && run maddpg-later python $S/maddpg.py $AM --later-malfunctions agent_3@175 --malfunction-mode lock --run-name r
if want maddpg-resume; then
  run maddpg-resume python $S/maddpg.py $(echo $AM | sed 's/--total-episodes 200/--total-episodes 170/') --keep-checkpoint --run-name r
  (cd $O/maddpg-resume && python $S/maddpg.py --resume --run-name r --total-episodes 200 >> stdout.txt 2>&1; echo "rc $?" >> stdout.txt)
fi
echo ALLDONE
