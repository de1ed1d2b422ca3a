"""Policies trained by the training consumer: one folder per policy, config next to model."""
