"""Rig description presets shipped with bubblebox (TOML, docs/rig-format.md)."""
