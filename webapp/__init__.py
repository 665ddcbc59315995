"""What operators and scripts touch, and the composition root: CLI, runtime, REST, viewer."""
