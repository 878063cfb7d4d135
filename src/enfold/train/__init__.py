"""Training stages of Enfold."""
