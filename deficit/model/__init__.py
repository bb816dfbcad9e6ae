"""Characters: skeleton + muscle set."""
