backend: csv
project: safe_metarl
