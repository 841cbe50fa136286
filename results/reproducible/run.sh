#!/bin/bash
export MKL_CBWR=COMPATIBLE ATEN_CPU_CAPABILITY=default
B="--total-episodes 2000 --malfunction-episode 1000 --checkpoint-every 500 --log-every 500"
python /work/snap22/gridworld_seeds.py vdn_ca --seeds 1 2 $B --run-name gridworld__ca-vdn > batched.log 2>&1
python /work/snap22/vdn_ca.py --seed 1 $B --run-name one__ca-vdn__1 > one.log 2>&1
cmp runs/gridworld__ca-vdn__1/eval.jsonl runs/one__ca-vdn__1/eval.jsonl && echo "seed 1 identical: batched and one seed, reproducible mode" > cmp.txt
