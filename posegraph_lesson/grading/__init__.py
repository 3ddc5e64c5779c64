"""The instructor's side of the exercises (the ``grader`` extra): the generator writing exercises/ from
solutions/ (generator, nbgrader_stubs), finding submissions and their cells (submissions), running each in a
confined kernel (sandbox, kernel), judging it out of the kernel's reach (grader), the CSV and feedback files
(report), and ``python -m posegraph_lesson grade`` (cli). Only the package's command line imports it.
"""
