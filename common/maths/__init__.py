"""The maths every node shares: the filter, the dynamics, consensus and fusion rules, graphs, metrics.

Pure: numpy only, no messages, no I/O.
"""
