defaults:
  - base_logger
backend: none
