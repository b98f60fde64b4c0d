"""The `ehs-hil` command line: one module per subcommand (each registers its own parser)."""
