# BEACONLOC_ZENOH_IMAGE built here (deploy/images/build-local.sh): NOT zenohd. There is no
# zenohd to install from Debian or PyPI, so this is the project's own Python router,
# `beaconloc router` (server/bus/router.py, the eclipse-zenoh package of the same Zenoh
# release as the eclipse/zenoh image), in the BeaconLoc image. It takes the arguments the
# stack gives zenohd, `--config /etc/zenoh/router.json5`, and opens that file as it is.
ARG BEACONLOC_IMAGE
FROM ${BEACONLOC_IMAGE}
ENTRYPOINT ["beaconloc", "router"]
EXPOSE 7447
CMD ["--config", "/etc/zenoh/router.json5"]
