"""Plotting (matplotlib lives only here; the algorithms never import it).

One module per pipeline stage; each function takes results and returns a matplotlib Figure.
"""
