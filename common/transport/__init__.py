"""How a node process talks: the transport seam (in memory and Zenoh), link emulation, the
shell every node process runs, its flags and CPU placement."""
