"""Training: losses (the joint circle loss) and the loop."""
