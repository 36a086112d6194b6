"""Training pieces shared by train/ and the timing harness: the L1 loss, the train step, the optimizer."""
