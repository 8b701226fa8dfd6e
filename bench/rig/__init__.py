"""The user's-rig toolchain: import photos, detect corners, show and compare calibrations, measure a sphere bar."""
