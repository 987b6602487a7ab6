"""Investigations around the product, one folder per question; each folder's README states the question, the command,
the answer and the commit. Run a script as a module from the repository root: `python -m experiments.<topic>.<name>`."""
