"""Pure science: every stage is a function of a resolved spec. No Ray, MLflow or store layout here."""
