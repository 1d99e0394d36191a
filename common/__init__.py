"""Small helpers every package may use: error types, device choice. Imports nothing of the project."""
