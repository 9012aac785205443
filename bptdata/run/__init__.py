"""Where a stage's units run: a local process pool or Ray tasks, and the sandbox children
that parse untrusted files."""
