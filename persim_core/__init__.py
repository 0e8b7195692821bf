"""What both floors stand on: atomic files and locks (``files``), the serial/Ray task runner
(``backend``), Markdown tables (``tables``) and the paper's tables as data (``paper``)."""
