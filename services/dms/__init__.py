"""The decision-making system: drives, wellbeing, motivation, object Q-learning."""
