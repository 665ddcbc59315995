"""Root of the tests. Its directory is on `sys.path` (pytest's default "prepend" import mode
puts it there when it loads this file), so test modules and conftests anywhere below import
the shared helpers as `sopra_test_support`."""
