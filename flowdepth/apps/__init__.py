"""End-to-end programs behind the CLI: generate, evaluate, predict, demo, ablation, benchmark."""
