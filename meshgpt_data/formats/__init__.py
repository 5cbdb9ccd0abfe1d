"""On-disk datasets: the spec, the writer (writer, results), a reader per format (decimated, tokenized).

May import meshgpt_data.mesh only; everything else reads and writes datasets through here.
"""

