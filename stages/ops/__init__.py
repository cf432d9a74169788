"""Pure array functions (no I/O, no cache): the math the stages bind to stores."""
