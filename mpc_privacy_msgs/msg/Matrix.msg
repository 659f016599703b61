# A dense real matrix stored row-major: entry (i, j) is data[i * cols + j].
# rows = cols = 0 and an empty data array mean "not sent".
uint32 rows        # number of rows
uint32 cols        # number of columns
float64[] data     # rows * cols entries, row-major (C order), dimensionless unless the field says otherwise
