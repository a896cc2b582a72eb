"""The paper's experiments as functions (recognition, control) and the one-command reproduction
with its report."""
