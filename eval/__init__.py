"""Evaluation of trained policies: `eval.protocol` is the paper's protocol (fixed seeded
start/goal sets per world, deterministic actions, all episodes in parallel); `gtrl eval`
runs it on a run folder or checkpoint."""
