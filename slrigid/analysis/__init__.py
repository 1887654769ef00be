"""Analysis layer: uncertainty, check, leave-one-out cross-validation, model comparison, reports."""
