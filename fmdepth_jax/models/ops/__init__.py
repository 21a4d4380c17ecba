"""The networks' building blocks: convolution, max pooling, nearest upsampling and BatchNorm."""
