"""The app layer: the `camsel` command line, above the four rooms (it may import any of them)."""
