"""Drivers: the DDPG agent and the reference (expert) driver; training and evaluation."""
