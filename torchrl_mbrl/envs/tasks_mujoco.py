"""Built-in Tasks for Gymnasium MuJoCo ids (and Pendulum-v1)."""
