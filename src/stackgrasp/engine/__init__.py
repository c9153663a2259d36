"""Training engine shared by both stages."""
