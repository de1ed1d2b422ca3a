"""The framework: stage contract, keys, artifact store, runner, config."""
