"""Datasets of image-question-answer triplets about the car's actions."""
