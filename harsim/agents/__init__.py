"""Agents that react to the recognised activities: oracle, reactive, tabular, policy search, stable-baselines3."""
