"""meshgpt data preparation."""
