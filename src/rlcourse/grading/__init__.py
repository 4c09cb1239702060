"""rlcourse-grade: rebuild each submission, run it in a sandboxed kernel, score it from a
trusted process, and write the gradebook, the CSV, feedback pages and Gradescope results."""
