"""The daemon and the `uavsched` command line."""
