"""The bottom layer: kernels, cloud generation and I/O, device arrays and the cell-list neighbour search."""
