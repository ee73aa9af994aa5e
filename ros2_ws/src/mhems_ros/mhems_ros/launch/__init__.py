"""``mhems emulate``'s side of a run: the request and its node parameters, the processes, the summary."""
