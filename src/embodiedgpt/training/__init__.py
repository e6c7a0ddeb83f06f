"""Training: which parameters each stage trains, the paper's optimiser and schedule (the trainer follows)."""
