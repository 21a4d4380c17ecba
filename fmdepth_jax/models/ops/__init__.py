"""The networks' building blocks: convolution, max pooling and BatchNorm."""
