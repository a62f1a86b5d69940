defaults:
  - base_logger
backend: csv
log_every: 10
