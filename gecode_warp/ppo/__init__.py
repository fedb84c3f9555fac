"""PPO for co-design: BodyGen's credit assignment, normalisers and the update."""
