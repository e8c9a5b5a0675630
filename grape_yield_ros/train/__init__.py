"""Training code (torch and friends: the ``training`` extra). Never imported at run time."""
