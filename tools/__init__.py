"""huntswarm tools: scenarios, in-process runner, metrics, plots, CLI."""
