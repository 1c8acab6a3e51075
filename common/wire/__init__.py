"""The wire: the messages nodes exchange, their codec, the key layout and plan signatures."""
