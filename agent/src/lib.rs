//! Advantage actor-critic (A2C) in Burn; see the A2C issue.
