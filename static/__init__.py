"""The landing page the API serves at / (shipped as package data)."""
