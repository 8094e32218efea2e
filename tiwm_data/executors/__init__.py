"""Executors that run a module-level function over argument tuples, yielding results as tasks finish.

`base` holds the protocol and what every executor shares, one module per implementation (`sequential`,
`local`, `ray`), and `factory.get_executor` picks one by name.
"""
