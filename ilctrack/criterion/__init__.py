"""The contraction criterion (paper eq. 44-47) and the figures of a law's own iteration operator."""
