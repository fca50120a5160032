"""Hydra configs of safe_metarl (a package so Hydra finds them when installed)."""
