"""What the service loads and serves: CIFAR-10, features, teams and the embedder
(resources), its batching and caches, the picture pools and PNGs, and the same outside a
web server (standalone)."""
