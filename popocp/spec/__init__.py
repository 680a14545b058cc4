"""Problem specs: the JSON schema, YAML loading with line numbers, safe expressions, validation and the Problem.

Nothing here imports casadi, scipy or matplotlib: a spec is checked before any numerics are loaded.
"""
