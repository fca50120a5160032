"""Hydra configs of safe_metarl (a package so Hydra finds them when installed).

Importing it stores the schema nodes the YAML files start from (`/schema/*`, the
dataclasses of `safe_metarl.algos.settings`) in Hydra's ConfigStore, so that
`initialize_config_module("safe_metarl.conf")` composes without importing anything else.
"""

from safe_metarl.algos.settings import register_configs

register_configs()
