"""The application layer: tools that combine rooms (launcher, figures, replay, evaluation, training)."""
