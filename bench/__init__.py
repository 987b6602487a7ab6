"""Speed benchmarks, each against a baseline measured in the same run (`make bench`), and the GPU check."""
