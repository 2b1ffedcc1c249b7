"""Visual question answering: encoders, models, training, evaluation, the Explainer."""
