# An offline stand-in for python:3.11-slim-bookworm, for machines that reach no image registry
# (docker/ci.sh builds it from a debootstrap'd bookworm imported as local/bookworm:base): Debian's
# own Python 3.11 in a venv on PATH, so `python` and `pip` are what the real image gives.
FROM local/bookworm:base
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv ca-certificates \
 && rm -rf /var/lib/apt/lists/* \
 && python3 -m venv /usr/local/python
ENV PATH=/usr/local/python/bin:$PATH
CMD ["python3"]
