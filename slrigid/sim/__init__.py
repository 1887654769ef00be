"""sim layer: synthetic rigs, rendered board images and their ground truth."""
