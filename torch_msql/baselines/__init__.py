"""The alternatives the paper compares with or rejects: identify-then-design (ARX model + ARE),
a critic network (Lightning) and gradient descent through the model (BPTT)."""
