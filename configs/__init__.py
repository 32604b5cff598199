"""The shipped presets (`*.toml`) and the bases they share (`bases/`), read as package data."""
