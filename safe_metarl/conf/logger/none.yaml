backend: none
project: safe_metarl
