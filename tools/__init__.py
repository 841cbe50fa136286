"""Offline tools: the multi-seed runner, the report, the ablation table, the Q inspector."""
