"""Use cases: take the session first, keyword-only arguments, never import fastapi."""
