"""NLP factories (return the problem and its handles; solver options are separate) and the
runnable scripts that solve them."""
