"""The scenario: one typed, validated configuration per run, and what follows from it alone
(start positions, the initial graph and weights)."""
