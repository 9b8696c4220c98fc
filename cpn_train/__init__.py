"""cpn_train: the Contact-Point Network, its dataset and the training loop."""
