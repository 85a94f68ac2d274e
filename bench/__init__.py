"""The bench harness: runner (timing, outputs), metrics, plots, reports and the `vislam` CLI."""
