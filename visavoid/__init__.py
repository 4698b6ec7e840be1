"""visavoid: vision-based obstacle avoidance for UAVs (avoidance core and companion)."""
