"""Learning: expert data collection, SFT and GRPO of the learned stages (joins sim and stages)."""
