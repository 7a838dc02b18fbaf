"""MLflow run logging (params, metrics, tags, artifacts) and the model registry."""
