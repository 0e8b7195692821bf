"""persim_agent: personalized simulators learned from persim_gym's offline datasets."""
