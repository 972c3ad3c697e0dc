"""`orthosis clinic`: the page a therapist runs a session from (workflow.py: what it
does, through the same host modules as the CLI; server.py: Starlette on localhost)."""
