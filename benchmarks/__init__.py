"""jparking's benchmarks (benchmarks/README.md). Run each as a module from the repository root,
`python -m benchmarks.bench_model ...`, or all of them with `python -m benchmarks.run`."""
