# openapi-python-client settings of scripts/contract.sh: no formatting hooks (ruff is not
# installed in the check's environment; the generated code is only imported, never kept).
post_hooks: []
