"""Small development studies whose numbers the README quotes (run as scripts; see each docstring)."""
