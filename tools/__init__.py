"""Tools around the SLAM system: flight simulator, dataset converters, benchmarks, the `lsg` CLI."""
