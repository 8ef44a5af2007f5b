"""Learning H and K from input/output data: probing, data collection, the quadratic features,
the batched Bellman least squares, identifiability and statuses, the learner contract (base),
multistep value iteration (eq. 28-33), policy iteration (Algorithm 1), the hybrid of the two and
the output guard for one physical trajectory."""
