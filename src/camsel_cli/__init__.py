"""The command-line layer: the `camsel` command and its sub-commands, above the four packages
(sim, camnode, coordinator and the shared kernel camsel), which it may import; none of them
imports it."""
