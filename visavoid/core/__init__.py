"""The avoidance core: types, camera model, tracker, criteria, guidance, avoider. No I/O."""
