"""Robot descriptions (TOML) and the URDF generated from them, shipped as package data."""
