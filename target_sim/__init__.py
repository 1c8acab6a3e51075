"""target_sim package."""
