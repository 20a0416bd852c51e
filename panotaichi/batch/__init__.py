"""`panotaichi batch`: many scenes at once, one `panotaichi stream` per scene as a Ray task.

    plan.py     the scenes of a batch (arguments and --list), their run folders and names, what
                each needs (skip a complete run, resume an interrupted one, start a new one)
    task.py     one scene's stream, in a process of its own, on whichever node Ray picks (no Ray
                import: it runs the same without Ray)
    driver.py   Ray: start or join a cluster, submit the tasks, the progress, Ctrl-C
    summary.py  DIR/summary.csv, summary.md and summary.png

Ray is imported only by driver.py and matplotlib only by summary.write_plot, so the rest of
panotaichi works without the `batch` extra.
"""
