"""BVH files: the in-memory clip (data), reading with checks (parse), writing (write)."""
