"""stomax bench."""
