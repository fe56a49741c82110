"""Low-light image enhancement (adaptive gamma, CLAHE and baselines)."""
