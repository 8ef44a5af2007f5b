"""The plant and its world, with a model: the plant, the reference generator (exosystem), the
windowed state reconstruction (Lemma 1), the closed loop and its utility, measurement noise, the
model-based ground truth H*, K* (discounted Riccati) and the evaluation of a gain. Nothing here
learns; the learners above use it as a simulator and for the truth they are judged against."""
