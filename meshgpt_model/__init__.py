"""meshgpt models."""
