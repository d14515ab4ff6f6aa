"""A learned allocator distilled from the rolling-horizon solver (DAgger), flown without search."""
