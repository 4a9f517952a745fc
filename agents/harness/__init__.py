"""The experiment harness: the episode core, records and resume, the comparison, figures and the CLI.

Apart from the controllers (:mod:`agents`), which never import it.
"""
