"""What the PaliGemma + Gemma-expert families (pi0, pi0.5) share: geometry, local builds,
checkpoints, the adapter base and the analytic FLOP formula. Not a family itself (no presets)."""
