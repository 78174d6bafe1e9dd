"""stomax adapters: one plugin per upstream codebase."""
