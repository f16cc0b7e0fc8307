"""Training, system identification and sweeps — not built yet (issues #4, #5, #6)."""
