# Compose file for the container image built by the top-level Dockerfile.
# Not tested here (these machines have no container engine).
services:
  fzascan:
    build: ..
    image: fzascan:latest
    restart: unless-stopped
    env_file: fzascan.env
    environment:
      FZASCAN_HOST: 0.0.0.0          # inside the container; publish only to loopback below
      FZASCAN_JOURNAL_PATH: /data/journal.sqlite3
    ports:
      - "127.0.0.1:8000:8000"
    volumes:
      - fzascan-data:/data
    devices:
      - /dev/bus/usb:/dev/bus/usb    # the USB3 Vision camera for Aravis
volumes:
  fzascan-data:
