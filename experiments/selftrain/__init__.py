"""Self-training ablation of SimFuse3D on the synthetic world (issue 7). See README.md."""
