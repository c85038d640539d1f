"""tdterm's terminal handlers inside other libraries' learners (imported only when used)."""
