"""Built-in Tasks for Gymnasium-Robotics ids and mbrl/CartPoleSwingUp-v0."""
